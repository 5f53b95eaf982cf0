"""What every solver backend shares: the residuals flattened to one vector, the optimistix solve
of the fit energy, the jaxopt backend, and the compile cache of solves.

A solver object holds hyperparameters only; the problem (an :class:`~sfs_jax.energy.Problem`)
travels as optimistix's ``args``.  So one solver serves every problem and a vmapped batch of
problems, and the compiled program of a solve depends on the *structure* of its arguments —
pytree structure (static fields included), each array's shape, dtype and sharding, the value of
each Python scalar — never on which objects they are: :func:`program_key` is that structure,
and :func:`compiled_solve` compiles a solve once per key.
"""

from __future__ import annotations

import sys
import types
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import jaxopt
import numpy as np
import optimistix as optx
from jax.flatten_util import ravel_pytree

from ..energy import Problem, residuals

__all__ = [
    "StepPrinter",
    "clear_compiled",
    "compile_cached",
    "compiled_solve",
    "flatten_residuals",
    "jaxopt_least_squares",
    "num_compiled",
    "program_key",
    "ravel_residuals",
    "solve_least_squares",
]


# --------------------------------------------------------------------------- flattening


def ravel_residuals(res) -> jax.Array:
    """One vector of every leaf of a residual pytree (a tuple of arrays, a dict …), raveled
    and concatenated in the pytree's leaf order."""
    return jnp.concatenate([jnp.ravel(r) for r in jax.tree.leaves(res)])


def flatten_residuals(fn: Callable, free0):
    """(x0, unravel, flat): the variables ``free0`` (a pytree) as one vector x0, ``unravel``
    mapping such a vector back to the pytree, and ``flat(x, args) = ravel_residuals(fn(unravel(x),
    args))`` — the residual vector of ``fn`` (e.g. :func:`~sfs_jax.energy.residuals`) as a
    function of that vector, for the solvers that take vectors (scipy, jaxopt, a dense LM)."""
    x0, unravel = ravel_pytree(free0)

    def flat(x, args):
        return ravel_residuals(fn(unravel(x), args))

    return x0, unravel, flat


# --------------------------------------------------------------------------- solves


@eqx.filter_jit
def solve_least_squares(solver, free0: dict, problem: Problem, max_steps: int):
    """optimistix least squares of the energy's residuals over ``free0`` (``problem`` is the
    solve's ``args``): a pure, jittable function of arrays (so it vmaps over a batch of
    problems with one ``solver``); returns the value, the step count and the result code."""
    sol = optx.least_squares(residuals, solver, free0, args=problem, max_steps=max_steps, throw=False)
    return sol.value, sol.stats["num_steps"], sol.result


def jaxopt_least_squares(free0: dict, problem: Problem, max_steps: int, rtol: float, atol: float):
    """jaxopt's Levenberg–Marquardt (matrix-free) on the flattened residuals; returns (value
    like ``free0``, steps, ``"successful"`` or ``"max_steps_reached"``)."""
    x0, unravel, fun = flatten_residuals(residuals, free0)
    lm = jaxopt.LevenbergMarquardt(
        residual_fun=fun, maxiter=max_steps, tol=atol, xtol=rtol, gtol=atol, materialize_jac=False, jit=True
    )

    @jax.jit
    def run(x0, problem):
        res = lm.run(x0, problem)
        return res.params, res.state.iter_num

    x, it = run(x0, problem)
    return unravel(x), int(it), "successful" if int(it) < max_steps else "max_steps_reached"


class StepPrinter(eqx.Module):
    """An optimistix ``verbose`` callable printing each step's cost and step size under a
    name.  A module (the name a static field), not a closure: printers of one name are equal,
    so their solves share one compiled program."""

    name: str = eqx.field(static=True)

    def __call__(self, **kw):
        jax.debug.print(
            self.name + " step {s}: cost {c:.6e}  step size {ss:.3g}",
            s=kw["num_steps"][1],
            c=kw["loss_last_accepted_step"][1],
            ss=kw["step_size"][1],
        )


# --------------------------------------------------------------------------- compile cache

#: compiled solves of this process, by :func:`program_key` (a model ladder and a final refit
#: reuse them)
_COMPILED: dict = {}


def _module_function_key(f) -> tuple | None:
    """(module, qualified name) of a function that is that module's attribute by that name
    (so the name gives the same function back); None for lambdas, closures and the like."""
    mod, qual = getattr(f, "__module__", None), getattr(f, "__qualname__", None)
    if not mod or not qual or "<" in qual:
        return None
    obj = sys.modules.get(mod)
    for part in qual.split("."):
        obj = getattr(obj, part, None)
    return ("function", mod, qual) if obj is f else None


def _leaf_key(x) -> tuple | None:
    """What a compiled program depends on in one pytree leaf, or None when that is not
    structural (an object known only by its identity)."""
    if isinstance(x, jax.Array):
        return ("array", tuple(x.shape), str(x.dtype), bool(x.weak_type), x.sharding)
    if isinstance(x, (np.ndarray, np.generic)):
        return ("array", tuple(np.shape(x)), str(x.dtype), False, None)
    if isinstance(x, (bool, int, float, complex, str, bytes, type(None))):
        return ("py", type(x).__name__, x)
    if isinstance(x, np.dtype):
        return ("dtype", str(x))
    if isinstance(x, (types.FunctionType, types.BuiltinFunctionType)):
        return _module_function_key(x)
    return None


def program_key(args) -> tuple | None:
    """The structure a compiled solve of ``args`` depends on: the pytree structure (the static
    fields of equinox modules included), each array's shape, dtype, weak type and sharding, the
    value of each Python scalar, and the module and name of each module-level function (a norm,
    a ``verbose`` default).  None when some leaf is known only by its identity (a lambda, a
    closure, an arbitrary object) or a static field is unhashable: such a solve is compiled
    without caching, since two of them may compute different things."""
    leaves, treedef = jax.tree_util.tree_flatten(args)
    sig = []
    for x in leaves:
        k = _leaf_key(x)
        if k is None:
            return None
        sig.append(k)
    key = (treedef, tuple(sig))
    try:
        hash(key)
    except TypeError:  # an unhashable static field
        return None
    return key


def compiled_solve(solver, free0: dict, problem: Problem, max_steps: int, announce: Callable | None = None):
    """The compiled :func:`solve_least_squares` for arguments of this structure: from the cache
    when one was compiled before (whatever the arrays' values, whichever solver object of
    equal hyperparameters), else compiled now (and kept, unless :func:`program_key` is None;
    ``announce()`` is called first: a compile may take a minute, or come from JAX's persistent
    cache).  Call it with the same arguments: ``compiled(solver, free0, problem, max_steps)``."""
    return compile_cached(
        _COMPILED,
        program_key((solver, free0, problem, max_steps)),
        solve_least_squares,
        (solver, free0, problem, max_steps),
        announce,
    )


def compile_cached(cache: dict, key, fn, args: tuple, announce: Callable | None = None):
    """``fn.lower(*args).compile()``, kept in ``cache`` under ``key`` and taken from it when
    there (``key`` None: compiled, not kept); ``announce()`` runs before a compile."""
    compiled = cache.get(key) if key is not None else None
    if compiled is None:
        if announce is not None:
            announce()
        compiled = fn.lower(*args).compile()
        if key is not None:
            cache[key] = compiled
    return compiled


def num_compiled() -> int:
    """How many compiled solves the cache holds."""
    return len(_COMPILED)


def clear_compiled() -> None:
    """Forget the compiled solves of this process (their executables are then freed)."""
    _COMPILED.clear()
