"""Geometric multigrid V-cycle used as the CG preconditioner of the structured LM step.

The slow modes of a depth-map shading problem are smooth (a tilt, a bulge, the depth scale), so
a per-pixel preconditioner barely helps; a multigrid cycle removes them on coarse grids.

* Prolongation P: bilinear interpolation from the coarse grid (node i ↔ fine node 2i);
  restriction R = Pᵀ, written out by hand (full weighting), since a ``linear_transpose`` of
  P is much slower on XLA's CPU backend.
* Coarse operators are Galerkin products A_{ℓ+1} = R A_ℓ P, assembled once per LM step as
  5 × 5 stencils of F × F blocks by probing with a 5 × 5 colouring (a Galerkin stencil of a
  radius-2 operator with bilinear transfer has radius 2 again).
* Smoother: damped block Jacobi (symmetric pre/post sweeps, so the cycle is a symmetric
  positive definite preconditioner); coarsest grid: a dense solve.

Arrays are stacked fields (H, W, F) throughout.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

from ..geometry import shift

__all__ = ["prolong", "restrict", "coarse_shape", "extract_stencil", "apply_stencil", "Hierarchy", "build_hierarchy", "v_cycle"]

_OFFSETS = [(du, dv) for dv in range(-2, 3) for du in range(-2, 3)]


def coarse_shape(shape):
    return ((shape[0] + 1) // 2, (shape[1] + 1) // 2)


def _prolong_axis(c, n, axis):
    """1-D bilinear prolongation along ``axis``: f[2i] = c[i], f[2i+1] = (c[i] + c[i+1])/2."""
    c = jnp.moveaxis(c, axis, 0)
    nxt = jnp.concatenate([c[1:], jnp.zeros_like(c[:1])], 0)
    f = jnp.stack([c, 0.5 * (c + nxt)], 1).reshape((2 * c.shape[0],) + c.shape[1:])[:n]
    return jnp.moveaxis(f, 0, axis)


def _restrict_axis(f, nc, axis):
    """Exact transpose of :func:`_prolong_axis`: c[i] = f[2i] + (f[2i-1] + f[2i+1])/2."""
    f = jnp.moveaxis(f, axis, 0)
    pad = 2 * nc - f.shape[0]
    f = jnp.concatenate([f, jnp.zeros((pad,) + f.shape[1:], f.dtype)], 0)
    fe, fo = f[0::2], f[1::2]
    prev = jnp.concatenate([jnp.zeros_like(fo[:1]), fo[:-1]], 0)
    return jnp.moveaxis(fe + 0.5 * (fo + prev), 0, axis)


def prolong(c, fine_shape):
    """Bilinear prolongation of (Hc, Wc, ...) to (H, W, ...)."""
    return _prolong_axis(_prolong_axis(c, fine_shape[0], 0), fine_shape[1], 1)


def restrict(f, shape_c):
    """Full-weighting restriction Pᵀ of (H, W, ...) to (Hc, Wc, ...)."""
    return _restrict_axis(_restrict_axis(f, shape_c[0], 0), shape_c[1], 1)


def apply_stencil(S, v):
    """(A v)_i = Σ_o S[i, o] v_{i+o} for a 5 × 5 stencil S (H, W, 25, F, F) and v (H, W, F)."""
    vp = jnp.pad(v, ((2, 2), (2, 2), (0, 0)))
    h, w = v.shape[:2]
    shifted = jnp.stack([vp[2 + dv : 2 + dv + h, 2 + du : 2 + du + w] for du, dv in _OFFSETS], axis=2)
    return jnp.einsum("hwkfg,hwkg->hwf", S, shifted)


def extract_stencil(apply_fn: Callable, shape, F: int, dtype):
    """The 5 × 5 stencil of a linear operator of radius ≤ 2 on (H, W, F) fields, by probing:
    25 colours × F fields.  For pixel i and the unique colour-c pixel j = i + o within radius
    2, S[i, o, :, f] = (A e_{c,f})_i."""
    h, w = shape
    v, u = jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij")
    eye = jnp.eye(F, dtype=dtype)

    def colour(S, c):
        cv, cu = c // 5, c % 5
        ind = ((u % 5 == cu) & (v % 5 == cv)).astype(dtype)
        tangents = eye[:, None, None, :] * ind[None, :, :, None]
        cols = jnp.moveaxis(jax.vmap(apply_fn)(tangents), 0, -1)  # (H, W, F_out, F_in)
        # offset of the colour-c pixel seen from pixel i, in [-2, 2]
        ou = (cu - u + 2) % 5 - 2
        ov = (cv - v + 2) % 5 - 2
        onehot = jax.nn.one_hot((ov + 2) * 5 + (ou + 2), 25, dtype=dtype)  # (H, W, 25)
        return S + onehot[..., None, None] * cols[:, :, None], None

    S0 = jnp.zeros((h, w, 25, F, F), dtype)
    return jax.lax.scan(colour, S0, jnp.arange(25))[0]


class Level(eqx.Module):
    stencil: Array  # (H, W, 25, F, F)
    inv_diag: Array  # (H, W, F, F)
    mask: Array  # (H, W, 1)


class Hierarchy(eqx.Module):
    """Coarse levels 1..L (stencils, inverse diagonal blocks, masks) and the coarsest grid's
    Cholesky factor."""

    levels: tuple
    coarsest_chol: Array
    coarsest_mask: Array
    omega: float = 0.6


def _inv_blocks(blocks, mask):
    F = blocks.shape[-1]
    eye = jnp.eye(F, dtype=blocks.dtype)
    d = jnp.diagonal(blocks, axis1=-2, axis2=-1)
    ok = mask & (jnp.min(d, -1) > 0)
    safe = jnp.where(ok[..., None, None], blocks, eye)
    return jnp.where(ok[..., None, None], jnp.linalg.inv(safe), 0.0)


def build_hierarchy(fine_apply: Callable, fine_shape, fine_mask, F: int, dtype, num_levels: int, omega=0.6):
    """Galerkin coarse stencils for ``num_levels`` coarse grids below the fine one."""
    levels = []
    shape, mask, apply_prev = fine_shape, fine_mask, fine_apply
    for _ in range(num_levels):
        cshape = coarse_shape(shape)
        cmask = restrict(mask.astype(dtype), cshape) > 0
        prev_apply, prev_shape = apply_prev, shape

        def galerkin(vc, prev_apply=prev_apply, prev_shape=prev_shape, cshape=cshape, cmask=cmask):
            vc = vc * cmask[..., None]
            return restrict(prev_apply(prolong(vc, prev_shape)), cshape) * cmask[..., None]

        S = extract_stencil(galerkin, cshape, F, dtype)
        inv = _inv_blocks(S[:, :, 12], cmask)
        levels.append(Level(S, inv, cmask[..., None].astype(dtype)))
        shape, mask = cshape, cmask
        apply_prev = lambda v, S=S, m=cmask: apply_stencil(S, v * m[..., None]) * m[..., None]
    # dense solve on the coarsest grid
    n = shape[0] * shape[1] * F
    basis = jnp.eye(n, dtype=dtype).reshape((n,) + shape + (F,))
    A = jax.vmap(apply_prev)(basis).reshape(n, n).T
    mflat = jnp.broadcast_to(mask[..., None], shape + (F,)).reshape(n)
    A = jnp.where(mflat[:, None] & mflat[None, :], A, jnp.eye(n, dtype=dtype))
    A = 0.5 * (A + A.T)
    # Cholesky (SPD: a Galerkin product of the damped normal operator); a jitter keeps it
    # defined when the coarsest operator is only semi-definite
    jitter = 1e-6 * jnp.mean(jnp.diagonal(A)) + jnp.finfo(dtype).tiny
    chol = jnp.linalg.cholesky(A + jitter * jnp.eye(n, dtype=dtype))
    return Hierarchy(tuple(levels), jnp.where(jnp.isfinite(chol), chol, 0.0), mflat.astype(dtype), omega)


def _smooth(apply_fn, inv_diag, mask, x, b, omega, sweeps):
    for _ in range(sweeps):
        r = b - apply_fn(x)
        x = x + omega * jnp.einsum("hwfg,hwg->hwf", inv_diag, r) * mask
    return x


def v_cycle(h: Hierarchy, fine_apply: Callable, fine_inv_diag, fine_mask, b, sweeps: int = 2):
    """One V-cycle for A x = b from x = 0 (symmetric: usable as a CG preconditioner)."""
    applies = [fine_apply] + [
        (lambda v, S=lv.stencil, m=lv.mask: apply_stencil(S, v * m) * m) for lv in h.levels
    ]
    invs = [fine_inv_diag] + [lv.inv_diag for lv in h.levels]
    masks = [fine_mask[..., None].astype(b.dtype)] + [lv.mask for lv in h.levels]
    shapes = [b.shape[:2]] + [lv.mask.shape[:2] for lv in h.levels]

    def cycle(level, rhs):
        if level == len(applies):
            return None
        if level == len(applies) - 1:
            # coarsest level: exact solve
            flat = rhs.reshape(-1) * h.coarsest_mask
            x = jax.scipy.linalg.cho_solve((h.coarsest_chol, True), flat)
            return (x * h.coarsest_mask).reshape(rhs.shape)
        A, inv, m = applies[level], invs[level], masks[level]
        x = _smooth(A, inv, m, jnp.zeros_like(rhs), rhs, h.omega, sweeps)
        r = rhs - A(x)
        ec = cycle(level + 1, restrict(r, shapes[level + 1]))
        x = x + prolong(ec, shapes[level]) * m
        return _smooth(A, inv, m, x, rhs, h.omega, sweeps)

    return cycle(0, b)
