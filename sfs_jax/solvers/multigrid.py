"""Stencil operators and a geometric multigrid V-cycle, used as the CG preconditioner of the
structured LM step.

The slow modes of a depth-map shading problem are smooth (a tilt, a bulge, the depth scale), so
a per-pixel preconditioner barely helps; a multigrid cycle removes them on coarse grids.

* Operators are 5 × 5 stencils of F × F blocks, stored channel-first as S (25, F, F, H, W) so
  every operation is an elementwise product of whole image planes (XLA:CPU vectorises those;
  layouts with tiny trailing axes ran ~10× slower).  Fields are (F, H, W).
* Prolongation P: bilinear interpolation from the coarse grid (node i ↔ fine node 2i);
  restriction R = Pᵀ, written out by hand (full weighting), since a ``linear_transpose`` of
  P is much slower on XLA's CPU backend.
* Coarse operators are Galerkin products A_{ℓ+1} = R A_ℓ P, assembled as stencils by probing
  with a 5 × 5 colouring (a Galerkin product of a radius-2 stencil with bilinear transfer has
  radius 2 again).
* Smoother: damped block Jacobi, symmetric pre/post sweeps, its damping ω on each grid held
  below 2/λ_max(D⁻¹A) (estimated by power iteration), so the cycle is a symmetric positive
  definite preconditioner; coarsest grid: a Cholesky solve.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from ..model._math import small_inverse

__all__ = [
    "OFFSETS",
    "Hierarchy",
    "Level",
    "apply_blocks",
    "apply_stencil",
    "block_inverse",
    "build_hierarchy",
    "coarse_shape",
    "extract_stencil",
    "galerkin_stencil",
    "jacobi_spectral_radius",
    "num_coarse_levels",
    "prolong",
    "restrict",
    "shift_plane",
    "shifted_planes",
    "smoother_damping",
    "stencil_mask",
    "v_cycle",
]

#: stencil slot k ↔ offset (du, dv); slot 12 is the centre
OFFSETS = [(du, dv) for dv in range(-2, 3) for du in range(-2, 3)]


def coarse_shape(shape):
    """Coarse node I sits on fine node 2I; a fine grid of even size gets one coarse node past its
    end, so that every fine node lies between two coarse ones and bilinear prolongation
    reproduces constants up to the border.  (With (n + 1) // 2 nodes the last fine row of an
    even grid got half a node: a mask reaching it — as every cropped mask does on some coarse
    level — left the coarse spaces without the constant, so the V-cycle did not correct the
    depth scale, the least observed mode of a near-light fit with albedo free, and LM crawled
    along it: a 128² fit stalled at depth error 8e-4 after 100 steps, now 4e-5 after 60.)"""
    return (shape[0] // 2 + 1, shape[1] // 2 + 1)


def num_coarse_levels(shape, max_levels: int, coarsest: int = 14) -> int:
    """Coarse grids to build: halve until the grid is at most ``coarsest`` pixels across (9–14
    on the shape buckets).  Each level is ~1 000 lines of the solve's program and ~2 s of its
    compile; a coarsest grid of ≤ 14² nodes is still a trivial dense Cholesky, so stopping at
    14 rather than 8 saves one level on every bucket (64²: compile −15 %, the solve no slower)."""
    n, k = min(shape), 0
    while n > coarsest and k < max_levels:
        n, k = coarse_shape((n, n))[0], k + 1
    return k


def shift_plane(x, du: int, dv: int):
    """y[..., v, u] = x[..., v + dv, u + du] on the last two axes, 0 outside."""
    h, w = x.shape[-2:]
    pad = [(0, 0)] * (x.ndim - 2) + [(max(-dv, 0), max(dv, 0)), (max(-du, 0), max(du, 0))]
    xp = jnp.pad(x, pad)
    v0, u0 = max(dv, 0), max(du, 0)
    return xp[..., v0 : v0 + h, u0 : u0 + w]


def shifted_planes(x, offsets):
    """:func:`shift_plane` of ``x`` by each of ``offsets``, stacked on a new first axis: one pad
    and a static slice per offset (a pad per offset made the program ~25 % longer)."""
    h, w = x.shape[-2:]
    r = max(max(abs(du), abs(dv)) for du, dv in offsets)
    xp = jnp.pad(x, [(0, 0)] * (x.ndim - 2) + [(r, r), (r, r)])
    return jnp.stack([xp[..., r + dv : r + dv + h, r + du : r + du + w] for du, dv in offsets])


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
    """Bilinear prolongation of (..., Hc, Wc) to (..., H, W)."""
    return _prolong_axis(_prolong_axis(c, fine_shape[0], -2), fine_shape[1], -1)


def restrict(f, shape_c):
    """Full-weighting restriction Pᵀ of (..., H, W) to (..., Hc, Wc)."""
    return _restrict_axis(_restrict_axis(f, shape_c[0], -2), shape_c[1], -1)


def apply_stencil(S, v):
    """(A v)_i = Σ_o S[o, :, :, i] v_{i+o}: S (25, F, F, H, W), v (F, H, W)."""
    f, h, w = v.shape
    vp = jnp.pad(v, ((0, 0), (2, 2), (2, 2)))

    # one multiply-add per offset, as a loop (stacking the 25 shifts first runs ~15x slower on
    # CPU; unrolled, the 25 offsets made every stencil product ~25 fusions of the program and
    # ran no faster: 0.9 ms against 0.9 ms at 256², F = 1, and 4.2 against 2.5 ms at F = 2)
    def add_offset(k, out):
        vk = jax.lax.dynamic_slice(vp, (0, k // 5, k % 5), (f, h, w))  # slot k = (du + 2) + 5 (dv + 2)
        return out + jnp.sum(S[k] * vk[None], axis=1)

    return jax.lax.fori_loop(0, 25, add_offset, jnp.zeros_like(v))


def apply_blocks(B, v):
    """Per-pixel block product (B v)_i = B[:, :, i] v_i: B (F, F, H, W), v (F, H, W)."""
    return jnp.sum(B * v[None], axis=1)


def block_inverse(B, mask):
    """Per-pixel inverse of F × F blocks (F, F, H, W); 0 where ``mask`` is off or the block
    has no positive diagonal."""
    F = B.shape[0]
    Bt = jnp.moveaxis(B, (0, 1), (-2, -1))
    d = jnp.diagonal(Bt, axis1=-2, axis2=-1)
    ok = mask & (jnp.min(d, -1) > 0)
    eye = jnp.eye(F, dtype=B.dtype)
    inv = small_inverse(jnp.where(ok[..., None, None], Bt, eye))
    inv = jnp.where(ok[..., None, None] & jnp.all(jnp.isfinite(inv), axis=(-2, -1), keepdims=True), inv, 0.0)
    return jnp.moveaxis(inv, (-2, -1), (0, 1))


def stencil_mask(m):
    """(25, 1, 1, H, W): 1 where both a stencil entry's row and its column pixel are in ``m``."""
    return (m * shifted_planes(m, OFFSETS))[:, None, None]


def extract_stencil(apply_fn: Callable, shape, F: int, dtype):
    """The 5 × 5 stencil (25, F, F, H, W) of a linear operator of radius ≤ 2 on (F, H, W)
    fields, by probing: 25 colours × F fields in one batch.  With colour c(i) = (u mod 5,
    v mod 5), pixel i sees exactly one colour-c pixel j = i + o within radius 2, so
    S[o, :, f, i] = (A e_{c(j), f})_i."""
    h, w = shape
    v, u = jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij")
    c = jnp.arange(25)[:, None, None]
    ind = ((u[None] % 5 == c % 5) & (v[None] % 5 == c // 5)).astype(dtype)  # (25, H, W)
    eye = jnp.eye(F, dtype=dtype)
    tangents = ind[:, None, None] * eye[None, :, :, None, None]  # (25 colours, F_in, F, H, W)
    # all 25·F probes in one batch (a loop over colours runs far slower on XLA:CPU)
    cols = jax.vmap(jax.vmap(apply_fn))(tangents)  # (25 colours, F_in, F_out, H, W)
    du = jnp.array([o[0] for o in OFFSETS])[:, None, None]
    dv = jnp.array([o[1] for o in OFFSETS])[:, None, None]
    colour = (u[None] + du) % 5 + 5 * ((v[None] + dv) % 5)  # (25 slots, H, W)
    S = jnp.take_along_axis(cols, colour[:, None, None], axis=0)  # (25 slots, F_in, F_out, H, W)
    return jnp.swapaxes(S, 1, 2)


#: the bilinear prolongation's fine offsets t of a coarse node (fine node 2I + t), weights 1, ½, ¼
_PROLONG_OFFSETS = [(tu, tv) for tv in (-1, 0, 1) for tu in (-1, 0, 1)]


def _galerkin_weights():
    """M[t] (25 coarse slots × 25 fine slots): A_c[I, I+D] = Σ_t Σ_o M[t][D, o] A_o(2I + t), the
    Galerkin product R·A·P written out: Σ over prolongation offsets t, t' with t + o − t' = 2D of
    w(t)·w(t')."""
    w1 = {-1: 0.5, 0: 1.0, 1: 0.5}
    M = np.zeros((len(_PROLONG_OFFSETS), 25, 25))
    for i, t in enumerate(_PROLONG_OFFSETS):
        for k, o in enumerate(OFFSETS):
            for t2 in _PROLONG_OFFSETS:
                du, dv = t[0] + o[0] - t2[0], t[1] + o[1] - t2[1]
                if du % 2 == 0 and dv % 2 == 0:
                    M[i, OFFSETS.index((du // 2, dv // 2)), k] += w1[t[0]] * w1[t[1]] * w1[t2[0]] * w1[t2[1]]
    return M


_GALERKIN_WEIGHTS = _galerkin_weights()


def galerkin_stencil(S, coarse_mask):
    """The coarse stencil R A P of a fine stencil (25, F, F, H, W) in closed form (what probing
    ``restrict ∘ apply_stencil ∘ prolong`` with 25 colours gives, without the probes): for each
    prolongation offset t, the fine stencil at the pixels 2I + t, mixed over slots by one small
    matrix product (XLA:CPU runs those far faster than hundreds of strided plane additions).
    Rows and columns outside ``coarse_mask`` are zero."""
    cshape = coarse_mask.shape
    h, w = S.shape[-2:]
    # the fine stencil at 2I + t for the 9 offsets t, then one contraction over (t, slot): one
    # pad and strided slices (not shifted_planes(...)[..., ::2, ::2], which materialises the 9
    # full-size shifts first and ran 5x slower: 110 against 22 ms at 256²)
    S = jnp.pad(S, [(0, 0)] * (S.ndim - 2) + [(1, 2 * cshape[0] - h + 1), (1, 2 * cshape[1] - w + 1)])
    rows, cols = 2 * cshape[0], 2 * cshape[1]
    subs = jnp.stack([S[..., 1 + tv : 1 + tv + rows : 2, 1 + tu : 1 + tu + cols : 2] for tu, tv in _PROLONG_OFFSETS])
    out = jnp.tensordot(jnp.asarray(_GALERKIN_WEIGHTS, S.dtype).transpose(1, 0, 2), subs, axes=2)
    return out * stencil_mask(coarse_mask.astype(S.dtype))


class Level(eqx.Module):
    stencil: Array  # (25, F, F, H, W)
    inv_diag: Array  # (F, F, H, W)
    mask: Array  # (1, H, W) float


class Hierarchy(eqx.Module):
    """Coarse levels 1..L (stencils, inverse diagonal blocks, masks) and the coarsest grid's
    Cholesky factor."""

    levels: tuple
    coarsest_chol: Array
    coarsest_mask: Array
    #: the smoother's damping on the fine grid and each coarse one (:func:`smoother_damping`)
    omegas: Array


def jacobi_spectral_radius(S, inv, mask, iterations: int = 10):
    """An estimate of λ_max(D⁻¹A), D the block diagonal of the stencil A, by power iteration
    from a fixed rough start (a slight underestimate, as power iteration gives)."""
    m = mask.astype(S.dtype)[None]
    h, w = mask.shape
    v, u = jnp.meshgrid(jnp.arange(h, dtype=S.dtype), jnp.arange(w, dtype=S.dtype), indexing="ij")
    x = jnp.broadcast_to(jnp.sin(12.9898 * u + 78.233 * v) * 43.7585 % 1.0 - 0.5, (S.shape[1], h, w)) * m
    tiny = jnp.finfo(S.dtype).tiny

    def step(_, state):
        x, _ = state
        y = apply_blocks(inv, apply_stencil(S, x)) * m
        lam = jnp.sqrt(_dot(y, y) / jnp.maximum(_dot(x, x), tiny))
        return y / jnp.maximum(jnp.sqrt(_dot(y, y)), tiny), lam

    # a loop, not unrolled: one stencil product per iteration and grid kept compile time flat
    return jax.lax.fori_loop(0, iterations, step, (x, jnp.asarray(0.0, S.dtype)))[1]


def _dot(a, b):
    return jnp.sum(a * b)


def smoother_damping(S, inv, mask, omega: float = 0.6):
    """Damping of the block-Jacobi smoother: ``omega``, lowered to 4/(3·1.1·λ_max(D⁻¹A)) where
    the operator needs it.  The V-cycle is SPD — a CG preconditioner — only while
    ω·λ_max(D⁻¹A) < 2; the depth stencil of a near-light fit with albedo eliminated has
    λ_max ≈ 3.6 on the fine grid, so a fixed 0.6 made the cycle indefinite there and CG
    stalled on the soft modes however many steps it ran."""
    lam = jacobi_spectral_radius(S, inv, mask)
    lam = jnp.where(jnp.isfinite(lam), lam, 0.0)  # a non-finite stencil: leave ω, CG stops on it
    return jnp.minimum(omega, 4.0 / (3.0 * 1.1 * jnp.maximum(lam, 1e-30)))


def build_hierarchy(fine_stencil, fine_mask, num_levels: int, omega=0.6, fine_inv=None):
    """Galerkin coarse stencils for ``num_levels`` grids below the fine one, the smoother's
    damping on each grid, and a Cholesky factor of the coarsest (dense) operator;
    ``fine_inv``: the fine grid's inverse diagonal blocks, when the caller has them."""
    F = fine_stencil.shape[1]
    dtype = fine_stencil.dtype
    levels = []
    S, mask = fine_stencil, fine_mask
    fine_inv = block_inverse(S[12], mask) if fine_inv is None else fine_inv
    omegas = [smoother_damping(S, fine_inv, mask, omega)]
    for _ in range(num_levels):
        shape = mask.shape
        cshape = coarse_shape(shape)
        cmask = restrict(mask.astype(dtype), cshape) > 0

        S = galerkin_stencil(S, cmask)  # S is zero off the mask (rows and columns), as query builds it
        levels.append(Level(S, block_inverse(S[12], cmask), cmask.astype(dtype)[None]))
        mask = cmask
        omegas.append(smoother_damping(S, levels[-1].inv_diag, mask, omega))
    # dense Cholesky on the coarsest grid
    shape = mask.shape
    n = F * shape[0] * shape[1]
    m = mask.astype(dtype)[None]
    basis = jnp.eye(n, dtype=dtype).reshape((n, F) + shape)
    A = jax.vmap(lambda e: (apply_stencil(S, e * m) * m).reshape(-1))(basis).T
    mflat = jnp.broadcast_to(m, (F,) + shape).reshape(n) > 0
    A = jnp.where(mflat[:, None] & mflat[None, :], A, jnp.eye(n, dtype=dtype))
    A = 0.5 * (A + A.T)
    # SPD (a Galerkin product of the damped normal operator); a jitter keeps the factor
    # defined when the coarsest operator is only semi-definite — relative to the precision:
    # float32's 1e-6 in float64 damps the coarse correction of the depth scale (~1e-7 of the
    # diagonal in a near-light fit with albedo free)
    jitter = max(8 * float(jnp.finfo(dtype).eps), 1e-12) * jnp.mean(jnp.diagonal(A)) + jnp.finfo(dtype).tiny
    chol = jnp.linalg.cholesky(A + jitter * jnp.eye(n, dtype=dtype))
    return Hierarchy(tuple(levels), jnp.where(jnp.isfinite(chol), chol, 0.0), mflat.astype(dtype), jnp.stack(omegas))


def _smooth(S, inv, m, x, b, omega, sweeps):
    for _ in range(sweeps):
        x = x + omega * apply_blocks(inv, b - apply_stencil(S, x)) * m
    return x


def v_cycle(h: Hierarchy, fine_stencil, fine_inv, fine_mask, b, sweeps: int = 1):
    """One V-cycle for A x = b from x = 0 (symmetric: usable as a CG preconditioner)."""
    stencils = [fine_stencil] + [lv.stencil for lv in h.levels]
    invs = [fine_inv] + [lv.inv_diag for lv in h.levels]
    masks = [fine_mask.astype(b.dtype)[None]] + [lv.mask for lv in h.levels]

    def cycle(level, rhs):
        if level == len(stencils) - 1:
            flat = rhs.reshape(-1) * h.coarsest_mask
            x = jax.scipy.linalg.cho_solve((h.coarsest_chol, True), flat)
            return (x * h.coarsest_mask).reshape(rhs.shape)
        S, inv, m = stencils[level], invs[level], masks[level]
        x = _smooth(S, inv, m, jnp.zeros_like(rhs), rhs, h.omegas[level], sweeps)
        r = rhs - apply_stencil(S, x)
        shape_c = masks[level + 1].shape[-2:]
        ec = cycle(level + 1, restrict(r * m, shape_c) * masks[level + 1])
        x = x + prolong(ec, rhs.shape[-2:]) * m
        return _smooth(S, inv, m, x, rhs, h.omegas[level], sweeps)

    return cycle(0, b * masks[0])
