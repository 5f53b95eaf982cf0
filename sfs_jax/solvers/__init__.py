"""Least-squares solvers of the fit energy (:func:`sfs_jax.energy.residuals`).

A solver holds hyperparameters only; the problem (:class:`~sfs_jax.energy.Problem`) travels as
optimistix's ``args``, so one solver serves every problem of one model and a vmapped batch::

    solver = StructuredLevenbergMarquardt(PixelLayout(("depth", "albedo"), 1), rtol=1e-5)
    value, steps, result = solve_least_squares(solver, free0, problem, max_steps=50)
    batch = jax.vmap(lambda y, p: solve_least_squares(solver, y, p, 50))(stacked_free0, stacked_problems)

* :mod:`.structured` — the structured LM (optimistix's Gauss–Newton loop with a stencil /
  PCG / multigrid step; :class:`StructuredLevenbergMarquardt`, :class:`StructuredDescent`);
* :mod:`.multigrid` — its stencil operators and V-cycle;
* :mod:`.dense` — LM for a handful of parameters (:func:`dense_levenberg_marquardt`);
* :mod:`.sparse_jacobian` — the coloured sparse Jacobian and scipy's TRF on it;
* :mod:`.backends` — the residual flattening every vector-based backend uses
  (:func:`flatten_residuals`), the optimistix solve (:func:`solve_least_squares`), jaxopt's LM,
  and the compile cache of solves, keyed on structure (:func:`compiled_solve`,
  :func:`program_key`, :func:`clear_compiled`).
"""

from .backends import (
    StepPrinter,
    clear_compiled,
    compile_cached,
    compiled_solve,
    flatten_residuals,
    jaxopt_least_squares,
    num_compiled,
    program_key,
    ravel_residuals,
    solve_least_squares,
)
from .dense import dense_levenberg_marquardt
from .sparse_jacobian import SparseJacobian, scipy_least_squares
from .structured import PixelLayout, StructuredDescent, StructuredLevenbergMarquardt

__all__ = [
    "PixelLayout",
    "SparseJacobian",
    "StepPrinter",
    "StructuredDescent",
    "StructuredLevenbergMarquardt",
    "clear_compiled",
    "compile_cached",
    "compiled_solve",
    "dense_levenberg_marquardt",
    "flatten_residuals",
    "jaxopt_least_squares",
    "num_compiled",
    "program_key",
    "ravel_residuals",
    "scipy_least_squares",
    "solve_least_squares",
]
