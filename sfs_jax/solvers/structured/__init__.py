"""The structured Levenberg–Marquardt step for depth-map shading problems.

Each image residual at pixel i depends only on the pixel's *local quantities*
q_i = (z_i, ∂z/∂u_i, ∂z/∂v_i, a_i, s_i), and q = B·x is linear in the pixel fields x
(B = [I; D_u; D_v] for depth — the finite-difference stencil — and the identity for albedo and
specular).  So the Gauss–Newton matrix factors as

    JᵀJ = T' Bᵀ H B T' + J_pᵀ J_p,        H_i = Σ_k J_{q,ki}ᵀ J_{q,ki}   (P × P per pixel)

with T' the derivative of the raw → physical reparameterisation and J_p the (cheap, sparse)
priors.  H is summed over the images once per LM step, after which one product JᵀJ·v costs a
few stencils whatever the number of images.  The damped system

    (JᵀJ + λ·diag(JᵀJ)) δ = -Jᵀr          (Marquardt's scaling, λ = λ0 / step size)

is solved by conjugate gradients on JᵀJ assembled as a 5×5 stencil (by probing with a 5×5
colouring of the grid: same-coloured pixels' stencils do not overlap), preconditioned by its
per-pixel diagonal blocks or a geometric multigrid V-cycle (:mod:`sfs_jax.solvers.multigrid`).

Free variables shared by all pixels (light radii, positions, a global specular lobe, gains:
G scalars) join the same step through the Schur complement of the pixel block A:

    [A B; Bᵀ C] [δp; δg] = −[∇p; ∇g],   (C − BᵀA⁻¹B) δg = −∇g + BᵀA⁻¹∇p,

B = J_pixᵀJ_g and C = J_gᵀJ_g from G JVPs once per LM step, A⁻¹B by G more CG solves batched
with the pixel step's own.  Shape and lights are coupled (a fit bends the shape to absorb a
light error), so solving them apart converges slowly along that valley.

:class:`StructuredDescent` is an optimistix descent, so :class:`StructuredLevenbergMarquardt`
is optimistix's Gauss–Newton loop (its trust-region search and termination) with this step.

One solver serves every problem: the solver and its descent hold hyperparameters (the
:class:`PixelLayout` is static structure, one per model), and the problem travels as
optimistix's ``args`` (see :mod:`.lm`).

Modules: :mod:`.layout` (the pixel fields' layout, the per-pixel blocks H and b),
:mod:`.stencils` (JᵀJ as 5 × 5 stencils), :mod:`.pcg` (the inner solve), :mod:`.schur`
(per-pixel elimination, the shared variables' blocks), :mod:`.descent` (the step),
:mod:`.lm` (the solver).
"""

from ..multigrid import num_coarse_levels
from .descent import StructuredDescent, StructuredState, split_prior
from .layout import (
    PixelLayout,
    differenced_derivative,
    gauss_newton_blocks,
    local_data_fn,
    local_tangent,
    phys_derivative,
    shared_names,
)
from .lm import StructuredLevenbergMarquardt, quiet
from .pcg import pcg, tree_dot
from .schur import CROSS, MIN_DAMPING, Elimination, damped_dense, local_fields, shared_blocks
from .stencils import data_stencil, difference_weights, local_entries, prior_stencil

__all__ = [
    "CROSS",
    "MIN_DAMPING",
    "Elimination",
    "PixelLayout",
    "StructuredDescent",
    "StructuredLevenbergMarquardt",
    "StructuredState",
    "damped_dense",
    "data_stencil",
    "difference_weights",
    "differenced_derivative",
    "gauss_newton_blocks",
    "local_data_fn",
    "local_entries",
    "local_fields",
    "local_tangent",
    "num_coarse_levels",
    "pcg",
    "phys_derivative",
    "prior_stencil",
    "quiet",
    "shared_blocks",
    "shared_names",
    "split_prior",
    "tree_dot",
]
