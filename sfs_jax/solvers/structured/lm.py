"""The structured Levenberg–Marquardt solver: optimistix's Gauss–Newton loop (its trust-region
search and termination) with the structured damped step of :mod:`.descent`.

The solver holds hyperparameters only; the problem is optimistix's ``args``:

    solver = StructuredLevenbergMarquardt(PixelLayout(("depth", "albedo"), 1))
    sol = optx.least_squares(residuals, solver, y0, args=problem)

so one solver serves every problem of that layout, and ``jax.vmap`` of that call over a stacked
batch of problems solves each.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx

from ...energy import Problem
from .descent import StructuredDescent
from .layout import PixelLayout

__all__ = ["FittedRMS", "StructuredLevenbergMarquardt", "cost_of", "quiet"]


def cost_of(f_info) -> jax.Array:
    """½ Σ r² of an optimistix ``FunctionInfo.ResidualJac`` (the residuals at its point)."""
    return 0.5 * sum(jnp.sum(r * r) for r in jax.tree.leaves(f_info.residual))


class FittedRMS(eqx.Module):
    """The root mean square of a pytree over the fitted pixels: sqrt(Σ x² / n), where a leaf
    laid out on the grid (the mask's (H, W) as two consecutive axes) counts only its elements
    at mask pixels in n, and any other leaf (a light, a gain) counts all of its elements.

    The termination tests' norm.  optimistix's ``rms_norm`` counts every element, so pixels
    outside the mask (the crop's corners, the bucket's padding), whose steps and residuals are
    zero, diluted it, and padding a 107² crop to its 128² bucket stopped a noise-free fit
    after 6 steps at 50× the depth error of the unpadded one."""

    mask: jax.Array

    def __call__(self, tree) -> jax.Array:
        grid = self.mask.shape
        share = jnp.mean(self.mask.astype(jnp.float32))
        total, count = 0.0, 0.0
        for x in jax.tree.leaves(tree):
            x = jnp.asarray(x)
            on_grid = any(x.shape[i : i + 2] == grid for i in range(x.ndim - 1))
            total = total + jnp.sum(jnp.square(x))
            count = count + x.size * (share if on_grid else 1.0)
        return jnp.sqrt(total / jnp.maximum(count, 1.0))


def quiet(**kwargs):
    """No per-step printing (a module-level function, so solvers compare equal and jit caches hit)."""


class StructuredLevenbergMarquardt(optx.AbstractGaussNewton):
    """optimistix's Gauss–Newton loop with the structured damped step and a trust-region
    search that lowers λ quickly after good steps.

    ``layout`` the free pixel fields; ``rtol``, ``atol``, ``ftol`` the termination; ``lambda0``,
    ``cg_steps``, ``cg_rtol``, ``multigrid`` the step's (:class:`StructuredDescent`).  Its
    ``init`` and ``step`` bind the solve's ``args`` (the problem) to the descent."""

    rtol: float
    atol: float
    ftol: float
    norm: Callable
    descent: StructuredDescent
    search: optx.ClassicalTrustRegion
    verbose: Callable

    def __init__(
        self,
        layout: PixelLayout,
        rtol=1e-5,
        atol=1e-6,
        lambda0=1e-3,
        cg_steps=20,
        cg_rtol=3e-3,
        multigrid=6,
        verbose=None,
        norm=optx.rms_norm,
        ftol=0.0,
    ):
        self.rtol, self.atol, self.ftol, self.norm = rtol, atol, ftol, norm
        self.descent = StructuredDescent(layout, lambda0, cg_steps, cg_rtol, multigrid)
        self.search = optx.ClassicalTrustRegion(high_cutoff=0.5, low_cutoff=0.01, high_constant=4.0, low_constant=0.25)
        self.verbose = verbose if verbose is not None else quiet

    def bind(self, args: Problem) -> StructuredLevenbergMarquardt:
        """This solver with its descent bound to the problem ``args`` of one solve, and its
        termination norm (at its default, the RMS) taken over the problem's fitted pixels."""
        bound = eqx.tree_at(lambda s: s.descent, self, self.descent.bind(args))
        if self.norm is optx.rms_norm:
            bound = eqx.tree_at(lambda s: s.norm, bound, FittedRMS(args.mask))
        return bound

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        return optx.AbstractGaussNewton.init(self.bind(args), fn, y, args, options, f_struct, aux_struct, tags)

    def step(self, fn, y, args, options, state, tags):
        """optimistix's step, and a stop once an accepted step is small in y alone.

        optimistix stops when the step *and* each residual's change are within
        ``atol + rtol·|·|``; scipy's TRF (and MINPACK) stop when either is.  The residual test
        is absolute per residual: once a fit reaches the floor of its residuals (discretisation,
        float32 rounding) they keep moving by ~atol per step while the cost creeps down 2–4 %
        per step, and a 512² depth fit whose error was final by step 10 ran 34 steps."""
        solver = self.bind(args)
        y_new, new_state, aux = optx.AbstractGaussNewton.step(solver, fn, y, args, options, state, tags)
        accepted = new_state.num_accepted_steps > state.num_accepted_steps
        moved = solver.norm(
            jax.tree.map(
                lambda a, b, r: jnp.abs(a - b) / (self.atol + self.rtol * jnp.abs(r)),
                y_new,
                y,
                self._step_scale(y_new, args),
            )
        )
        # ... or once an accepted step lowers the cost by less than ftol·cost (scipy's ftol): at
        # a noisy fit's floor the cost falls by a fraction of a per cent a step for dozens of
        # steps that change no figure (benchmarks/tolerance.py)
        # (ftol is static: at 0, the default, the program holds no cost test)
        small = moved < 1
        if self.ftol > 0:
            before = cost_of(state.f_info)
            small = small | (before - cost_of(new_state.f_info) <= self.ftol * before)
        small = accepted & ~state.first_step & small  # the first step only evaluates y
        new_state = eqx.tree_at(lambda s: s.terminate, new_state, new_state.terminate | small)
        return y_new, new_state, aux

    def _step_scale(self, y, problem: Problem):
        """What rtol scales in the step test: y, with a depth measured from z₀ (u near 0) as
        log z = u + log z₀, so it is the test log z gets."""
        ref = problem.depth_ref
        if ref is None or "depth" not in y:
            return y
        z0 = ref[0]
        return {**y, "depth": y["depth"] + jnp.log(jnp.where(z0 > 0, z0, 1.0))}
