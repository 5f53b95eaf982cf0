"""Schur complements of the structured LM step: the per-pixel fields (albedo, specular maps
without a smoothness prior) eliminated pixel by pixel, and the Gauss–Newton blocks of the
variables shared by all pixels (lights, a global specular lobe, gains), which join the step
through the Schur complement of the pixel block A:

    [A B; Bᵀ C] [δp; δg] = −[∇p; ∇g],   (C − BᵀA⁻¹B) δg = −∇g + BᵀA⁻¹∇p.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from jaxtyping import Array

from ...energy import Problem, residuals
from ..backends import ravel_residuals
from ..multigrid import OFFSETS, apply_blocks, block_inverse, shift_plane
from .layout import PixelLayout, shared_names

__all__ = ["CROSS", "MIN_DAMPING", "Elimination", "damped_dense", "local_fields", "shared_blocks"]

#: the least Marquardt damping, relative to the (floored) diagonal, once λ has fallen to ~0.
#: It must stay far below the depth-scale valley of a near-light fit with albedo free, whose
#: eigenvalue is ~1e-8 of the diagonal: at 1e-7 every pure Gauss–Newton step shrank that
#: mode's step ~8×, and a 256² sphere crept 12 % a step to max_steps (40 steps, depth relative
#: RMSE 9.6e-4) where 1e-12 converges in 13 from the same start (2.4e-6); benchmarks/fit_speed.py,
#: from its estimated start, 20 steps
MIN_DAMPING = 1e-12

#: the offsets through which a pixel's own fields (albedo, specular) couple to the depth: a
#: pixel's local quantities read the depth at the pixel and its four neighbours
CROSS = [k for k, (du, dv) in enumerate(OFFSETS) if abs(du) + abs(dv) <= 1]


def local_fields(layout: PixelLayout, problem: Problem):
    """(Z, E): the stacked field indices of the depth and of the fields that couple to each other
    only within their pixel — albedo and specular maps without a smoothness prior, which the
    step eliminates per pixel — or None when there is nothing to eliminate.  It depends on the
    problem's static structure alone (its loss terms)."""
    if "depth" not in layout.names or len(layout.names) == 1:
        return None
    terms = problem.loss.terms
    E, i = [], 0
    for n in layout.names:
        c = layout.channels(n)
        if n != "depth":
            if n in terms:  # a smoothness prior couples neighbouring pixels of this field
                return None
            E += list(range(i, i + c))
        i += c
    Z = [j for j in range(layout.num_fields) if j not in E]
    return tuple(Z), tuple(E)


class Elimination(eqx.Module):
    """The damped pixel block A with the per-pixel fields E eliminated (a Schur complement):

        A = [A_ZZ A_ZE; A_EZ A_EE],  A_EE block-diagonal over pixels,
        S = A_ZZ − A_ZE A_EE⁻¹ A_EZ  — again a 5 × 5 stencil, on the depth alone;

    A x = r is solved by S x_Z = r_Z − A_ZE A_EE⁻¹ r_E and x_E = A_EE⁻¹ (r_E − A_EZ x_Z).
    The depth's solve then has one field instead of 1 + C (+1), and CG and the multigrid see the
    depth's own conditioning: the albedo's coupling to it is solved exactly at every step."""

    stencil: Array  # S (25, |Z|, |Z|, H, W)
    A_ze: Array  # (25, |Z|, |E|, H, W)
    A_ez: Array  # (25, |E|, |Z|, H, W)
    inv_ee: Array  # A_EE⁻¹ (|E|, |E|, H, W)
    Z: tuple = eqx.field(static=True)
    E: tuple = eqx.field(static=True)

    def __init__(self, A, fields, mask):
        Z, E = fields
        self.Z, self.E = Z, E
        zi, ei = np.asarray(Z), np.asarray(E)
        self.A_ze = A[:, zi][:, :, ei]
        self.A_ez = A[:, ei][:, :, zi]
        self.inv_ee = block_inverse(A[12][ei][:, ei], mask)
        S = A[:, zi][:, :, zi]
        for k1 in CROSS:  # row i, eliminated pixel m = i + o1, column j = m + o2
            o1 = OFFSETS[k1]
            inv_m = shift_plane(self.inv_ee, *o1)
            left = jnp.einsum("zehw,efhw->zfhw", self.A_ze[k1], inv_m)
            for k2 in CROSS:
                o2 = OFFSETS[k2]
                k = OFFSETS.index((o1[0] + o2[0], o1[1] + o2[1]))
                S = S.at[k].add(-jnp.einsum("zfhw,fyhw->zyhw", left, shift_plane(self.A_ez[k2], *o1)))
        self.stencil = S

    def reduce(self, r):
        """r_Z − A_ZE A_EE⁻¹ r_E for a full right-hand side r (F, H, W)."""
        rz, re = r[np.asarray(self.Z)], r[np.asarray(self.E)]
        y = apply_blocks(self.inv_ee, re)
        return rz - sum(apply_blocks(self.A_ze[k], shift_plane(y, *OFFSETS[k])) for k in CROSS)

    def back(self, r, xz):
        """The full solution (F, H, W) from the depth's x_Z."""
        re = r[np.asarray(self.E)]
        coupled = sum(apply_blocks(self.A_ez[k], shift_plane(xz, *OFFSETS[k])) for k in CROSS)
        xe = apply_blocks(self.inv_ee, re - coupled)
        x = jnp.zeros((len(self.Z) + len(self.E),) + xz.shape[1:], xz.dtype)
        return x.at[np.asarray(self.Z)].set(xz).at[np.asarray(self.E)].set(xe)


def shared_blocks(layout: PixelLayout, y: dict, problem: Problem):
    """The Gauss–Newton blocks of the shared variables g: C = J_gᵀJ_g (G × G), the coupling
    columns J_pixᵀ J_g (G, F, H, W) and J_gᵀ r — by G JVPs of the residuals (one per shared
    scalar) and G VJPs of their pixel part, each under ``lax.map`` (J_g is K·H·W × G)."""
    names = shared_names(layout, y)
    g0, unravel = ravel_pytree({n: y[n] for n in names})
    pix = {n: y[n] for n in layout.names}
    r, vjp_pix = jax.vjp(lambda p: ravel_residuals(residuals({**p, **unravel(g0)}, problem)), pix)
    basis = jnp.eye(g0.size, dtype=g0.dtype)
    jg = jax.lax.map(
        lambda e: jax.jvp(lambda g: ravel_residuals(residuals({**pix, **unravel(g)}, problem)), (g0,), (e,))[1], basis
    )
    coupling = jax.lax.map(lambda t: layout.stack(vjp_pix(t)[0]), jg) * problem.mask
    return coupling, jg @ jg.T, jg @ r


def damped_dense(C, lam):
    """C + λ·diag(C) for the shared variables' block, the diagonal floored like the pixels'
    (a shared value no residual sees, e.g. a gauge-anchored gain, gets a step of 0)."""
    d = jnp.diagonal(C)
    floor = 1e-4 * jnp.mean(d) + jnp.finfo(C.dtype).tiny ** 0.5
    return C + jnp.diag((lam + MIN_DAMPING) * jnp.maximum(d, floor))
