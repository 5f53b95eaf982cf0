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
per-pixel diagonal blocks or a geometric multigrid V-cycle (:mod:`.multigrid`).

Free variables shared by all pixels (light radii, positions, a global specular lobe, gains:
G scalars) join the same step through the Schur complement of the pixel block A:

    [A B; Bᵀ C] [δp; δg] = −[∇p; ∇g],   (C − BᵀA⁻¹B) δg = −∇g + BᵀA⁻¹∇p,

B = J_pixᵀJ_g and C = J_gᵀJ_g from G JVPs once per LM step, A⁻¹B by G more CG solves batched
with the pixel step's own.  Shape and lights are coupled (a fit bends the shape to absorb a
light error), so solving them apart converges slowly along that valley.

:class:`StructuredDescent` is an optimistix descent, so :class:`StructuredLevenbergMarquardt`
is optimistix's Gauss–Newton loop (its trust-region search and termination) with this step.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from equinox.internal import ω
from jax.flatten_util import ravel_pytree
from jaxtyping import Array

from ..energy import (
    Problem,
    data_residuals_local,
    depth_from_raw,
    depth_local_quantities,
    prior_terms,
    residuals,
    to_physical,
)
from ..geometry import depth_gradients
from .multigrid import (
    OFFSETS,
    apply_blocks,
    apply_stencil,
    block_inverse,
    build_hierarchy,
    coarse_shape,
    shift_plane,
    stencil_mask,
    v_cycle,
)


def num_coarse_levels(shape, max_levels: int, coarsest: int = 8) -> int:
    """Coarse grids to build: halve until the grid is about ``coarsest`` pixels across."""
    n, k = min(shape), 0
    while n > coarsest and k < max_levels:
        n, k = coarse_shape((n, n))[0], k + 1
    return k

__all__ = ["PixelLayout", "StructuredDescent", "StructuredLevenbergMarquardt", "pcg", "gauss_newton_blocks", "num_coarse_levels"]


# --------------------------------------------------------------------------- layout


class PixelLayout(eqx.Module):
    """Which pixel fields are free and how they are laid out as channels.

    Field channels x (H, W, F): depth (1), albedo (C or 1), specular (1, per pixel).
    Local channels q (H, W, P): z, z_u, z_v (if depth is free), then albedo, specular."""

    names: tuple = eqx.field(static=True)
    albedo_channels: int = eqx.field(static=True)

    def channels(self, name):
        return self.albedo_channels if name == "albedo" else 1

    @property
    def num_fields(self):
        return sum(self.channels(n) for n in self.names)

    def stack(self, tree: dict):
        """dict of fields → channel-first (F, H, W)."""
        parts = []
        for n in self.names:
            x = tree[n]
            parts.append(jnp.moveaxis(x, -1, 0) if x.ndim == 3 else x[None])
        return jnp.concatenate(parts, axis=0)

    def unstack(self, x, like: dict):
        out, i = {}, 0
        for n in self.names:
            c = self.channels(n)
            out[n] = jnp.moveaxis(x[i : i + c], 0, -1) if like[n].ndim == 3 else x[i]
            i += c
        return out


def _phys_derivative(name, raw, problem: Problem):
    """d(physical)/d(raw) of one pixel field, elementwise."""
    if name == "depth":  # z = z₀·e^u or e^u: dz/du = z
        return depth_from_raw(raw, problem) if problem.log_depth else jnp.ones_like(raw)
    if name == "albedo":
        return jnp.exp(raw)
    if name == "specular":
        return jax.nn.sigmoid(raw)
    raise ValueError(name)


def _local_tangent(layout: PixelLayout, dphys: dict, mask, dg_dz):
    """q̇ = B·ẋ: local-quantity tangents (P, H, W) from physical field tangents; ``dg_dz`` is
    the derivative of the differenced field (1/z or z) with respect to z."""
    parts = []
    for n in layout.names:
        x = dphys[n]
        if n == "depth":
            zu, zv = depth_gradients(x * dg_dz, mask)
            parts += [x[None], zu[None], zv[None]]
        else:
            parts.append(jnp.moveaxis(x, -1, 0) if x.ndim == 3 else x[None])
    return jnp.concatenate(parts, axis=0)


# --------------------------------------------------------------------------- Gauss–Newton pieces


def _data_fn(layout: PixelLayout, y: dict, problem: Problem):
    """Data residuals as a function of the local quantities q (H, W, P), plus q at y."""
    raw = {**problem.init_raw, **y}
    params = to_physical(raw, problem)
    z, zu, zv = depth_local_quantities(raw, params, problem)
    parts = []
    if "depth" in layout.names:
        parts += [z[..., None], zu[..., None], zv[..., None]]
    if "albedo" in layout.names:
        a = params.material.albedo
        parts.append(a if a.ndim == 3 else a[..., None])
    if "specular" in layout.names:
        parts.append(params.material.specular[..., None])
    q0 = jnp.concatenate(parts, axis=-1)

    def fn(q):
        i = 0
        zz, uu, vv = z, zu, zv
        mat = params.material
        if "depth" in layout.names:
            zz, uu, vv = q[..., 0], q[..., 1], q[..., 2]
            i = 3
        if "albedo" in layout.names:
            c = layout.albedo_channels
            a = q[..., i : i + c] if params.material.albedo.ndim == 3 else q[..., i]
            mat = eqx.tree_at(lambda m: m.albedo, mat, a)
            i += c
        if "specular" in layout.names:
            mat = eqx.tree_at(lambda m: m.specular, mat, q[..., i])
        p = eqx.tree_at(lambda s: s.material, params, mat)
        return data_residuals_local(zz, uu, vv, p, problem)

    return fn, q0


def gauss_newton_blocks(layout: PixelLayout, y: dict, problem: Problem):
    """Per-pixel H = Σ_k J_qᵀ J_q (P, P, H, W) and b = Σ_k J_qᵀ r (P, H, W).

    One JVP per local quantity, run as a ``lax.map`` so each J_q is materialised once: XLA:CPU
    otherwise fuses the whole shading JVP into each of the P² reductions (8× slower)."""
    fn, q0 = _data_fn(layout, y, problem)
    p = q0.shape[-1]
    basis = jnp.eye(p, dtype=q0.dtype)[:, None, None, :] * jnp.ones_like(q0)[None]
    r = fn(q0)
    jq = jax.lax.map(lambda t: jax.jvp(fn, (q0,), (t,))[1], basis)  # (P, K, H, W[, C])
    if jq.ndim == 5:  # colour channels are more residuals of the same pixel
        jq = jnp.moveaxis(jq, -1, 1).reshape((p, -1) + jq.shape[2:4])
        r = jnp.moveaxis(r, -1, 0).reshape((-1,) + r.shape[1:3])
    H = jnp.sum(jq[:, None] * jq[None, :], axis=2)
    b = jnp.sum(jq * r[None], axis=1)
    return H, b


def _difference_weights(mask, du: int, dv: int):
    """Weights (w₋, w₀, w₊) of :func:`~sfs_jax.geometry.depth_gradients` along (du, dv) per pixel:
    g_u(i) = w₋ g(i−e) + w₀ g(i) + w₊ g(i+e) — central inside the mask, one-sided at its borders."""
    from ..geometry import shift

    fwd = mask & shift(mask, du, dv, False)
    bwd = mask & shift(mask, -du, -dv, False)
    central = fwd & bwd
    one_f, one_b = fwd & ~bwd, bwd & ~fwd
    f = lambda c: c.astype(jnp.float32)  # noqa: E731
    w_minus = -0.5 * f(central) - f(one_b)
    w_zero = -f(one_f) + f(one_b)
    w_plus = 0.5 * f(central) + f(one_f)
    return w_minus, w_zero, w_plus


def local_entries(layout: PixelLayout, tprime: dict, dg_dz, mask):
    """B·T' as sparse entries (p, f, offset, coefficient plane): q_p(i) = Σ c(i)·x_f(i + offset)
    over the entries, for the local quantities q = (z, g_u, g_v, albedo…, specular) and the
    free raw fields x (the chain rule of :func:`_local_tangent` written out)."""
    entries, p, f = [], 0, 0
    for n in layout.names:
        if n == "depth":
            t = tprime[n]
            e = t * dg_dz
            entries.append((0, f, (0, 0), t))
            for comp, (du, dv) in ((1, (1, 0)), (2, (0, 1))):
                wm, w0, wp = _difference_weights(mask, du, dv)
                entries.append((comp, f, (-du, -dv), wm.astype(e.dtype) * shift_plane(e, -du, -dv)))
                entries.append((comp, f, (0, 0), w0.astype(e.dtype) * e))
                entries.append((comp, f, (du, dv), wp.astype(e.dtype) * shift_plane(e, du, dv)))
            p, f = 3, f + 1
        else:
            t = tprime[n]
            planes = jnp.moveaxis(t, -1, 0) if t.ndim == 3 else t[None]
            for c in range(layout.channels(n)):
                entries.append((p, f, (0, 0), planes[c]))
                p, f = p + 1, f + 1
    return entries


def data_stencil(layout: PixelLayout, H, tprime: dict, dg_dz, mask):
    """The 5 × 5 stencil of T'BᵀHBT' in closed form: row pixel j = i + o, column j + (o' − o),
    value c(i)·H_i[p, p']·c'(i), over pairs of :func:`local_entries`."""
    F = layout.num_fields
    entries = local_entries(layout, tprime, dg_dz, mask)
    acc = {}
    for p, f, o, c in entries:
        for p2, f2, o2, c2 in entries:
            key = (OFFSETS.index((o2[0] - o[0], o2[1] - o[1])), f, f2)
            term = shift_plane(c * H[p, p2] * c2, -o[0], -o[1])  # value at i lands on j = i + o
            acc[key] = acc[key] + term if key in acc else term
    zero = jnp.zeros(mask.shape, H.dtype)
    return jnp.stack([jnp.stack([jnp.stack([acc.get((k, f, g), zero) for g in range(F)]) for f in range(F)])
                      for k in range(25)])


def prior_stencil(layout: PixelLayout, lin, kinds, y: dict, shape, dtype):
    """The 5 × 5 stencil of J_pᵀJ_p for the local priors, from 4·F JVPs: each prior residual
    couples a pixel with its right or lower neighbour (or none), so a 2 × 2 colouring of the
    grid separates the two pixels of every residual."""
    F = layout.num_fields
    h, w = shape
    v, u = jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij")
    colours = jnp.stack([((u % 2) == cu) & ((v % 2) == cv) for cv in (0, 1) for cu in (0, 1)]).astype(dtype)
    tangents = colours[:, None, None] * jnp.eye(F, dtype=dtype)[None, :, :, None, None]  # (4, F_in, F, H, W)
    flat = tangents.reshape((4 * F, F, h, w))
    outs = jax.lax.map(lambda t: lin(layout.unstack(t, y)), flat)  # tuple of (4F, H, W[, C])
    colour_of = lambda du, dv: ((u + du) % 2) + 2 * ((v + dv) % 2)  # noqa: E731
    S = jnp.zeros((25, F, F, h, w), dtype)
    for kind, out in zip(kinds, outs):
        out = out.reshape((4, F) + out.shape[1:])
        if out.ndim == 5:  # channels of one residual location
            out = jnp.moveaxis(out, -1, 2)
        else:
            out = out[:, :, None]
        # J at the residual's own pixel (a) and at its partner (b), (F, R, H, W)
        pick = lambda col: jnp.take_along_axis(out, col[None, None, None], axis=0)[0]  # noqa: E731
        a = pick(colour_of(0, 0))
        if kind == "pixel":
            S = S.at[12].add(jnp.sum(a[:, None] * a[None, :], axis=2))
            continue
        step = (1, 0) if kind == "right" else (0, 1)
        b = pick(colour_of(*step))
        aa = jnp.sum(a[:, None] * a[None, :], axis=2)
        bb = jnp.sum(b[:, None] * b[None, :], axis=2)
        ab = jnp.sum(a[:, None] * b[None, :], axis=2)
        S = S.at[12].add(aa)
        S = S.at[12].add(shift_plane(bb, -step[0], -step[1]))
        S = S.at[OFFSETS.index(step)].add(ab)
        S = S.at[OFFSETS.index((-step[0], -step[1]))].add(shift_plane(jnp.swapaxes(ab, 0, 1), -step[0], -step[1]))
    return S


def differenced_derivative(y: dict, problem: Problem):
    """d(differenced field)/dz at the current depth: 1 orthographic, -1/z² perspective."""
    z = to_physical({**problem.init_raw, **y}, problem).depth
    if problem.camera.orthographic:
        return jnp.ones_like(z)
    return -1.0 / (z * z)


# --------------------------------------------------------------------------- CG


def _tree_dot(a, b):
    return sum(jnp.sum(x * y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def pcg(matvec: Callable, b, precond: Callable, max_steps: int, rtol: float):
    """Preconditioned conjugate gradients on pytrees, stopping at ‖r‖ ≤ rtol‖b‖, after
    ``max_steps`` or at a breakdown (pᵀAp ≤ 0), whichever comes first — never NaN: a
    truncated solve is still a descent direction for LM.  Returns (x, steps)."""
    x0 = jax.tree.map(jnp.zeros_like, b)
    z0 = precond(b)
    rz0 = _tree_dot(b, z0)
    bnorm2 = _tree_dot(b, b)

    def cond(c):
        x, r, p, rz, k, done = c
        return (k < max_steps) & ~done

    def body(c):
        x, r, p, rz, k, done = c
        Ap = matvec(p)
        pAp = _tree_dot(p, Ap)
        ok = (pAp > 0) & jnp.isfinite(pAp)
        alpha = jnp.where(ok, rz / jnp.where(ok, pAp, 1.0), 0.0)
        x = (x**ω + alpha * p**ω).ω
        r = (r**ω - alpha * Ap**ω).ω
        zz = precond(r)
        rz_new = _tree_dot(r, zz)
        beta = jnp.where(rz > 0, rz_new / jnp.where(rz > 0, rz, 1.0), 0.0)
        p = (zz**ω + beta * p**ω).ω
        done = ~ok | (_tree_dot(r, r) <= rtol**2 * bnorm2)
        return x, r, p, rz_new, k + 1, done

    init = (x0, b, z0, rz0, jnp.array(0), bnorm2 == 0)
    x, *_, k, _ = jax.lax.while_loop(cond, body, init)
    return x, k


# --------------------------------------------------------------------------- per-pixel elimination

#: the offsets through which a pixel's own fields (albedo, specular) couple to the depth: a
#: pixel's local quantities read the depth at the pixel and its four neighbours
CROSS = [k for k, (du, dv) in enumerate(OFFSETS) if abs(du) + abs(dv) <= 1]


def local_fields(layout: PixelLayout, problem: Problem):
    """(Z, E): the stacked field indices of the depth and of the fields that couple to each other
    only within their pixel — albedo and specular maps without a smoothness prior, which the
    step eliminates per pixel — or None when there is nothing to eliminate."""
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


# --------------------------------------------------------------------------- descent


class _StructuredState(eqx.Module):
    y: dict
    grad: dict
    stencil: Array  # undamped JᵀJ without global terms, (25, F, F, H, W)
    global_rows: Array  # Jacobian rows of global residuals, (M, F, H, W)
    # the shared variables' block of JᵀJ (G = how many scalars are shared by all pixels):
    coupling: Array  # J_pixᵀ J_g, (G, F, H, W)
    shared_block: Array  # J_gᵀ J_g, (G, G)
    shared_grad: Array  # J_gᵀ r, (G,)


def shared_names(layout: PixelLayout, y: dict) -> tuple:
    """The free variables that are not pixel fields (lights, global material, gains)."""
    return tuple(n for n in y if n not in layout.names)


def _flat_residuals(y: dict, problem: Problem):
    return jnp.concatenate([jnp.ravel(r) for r in residuals(y, problem)])


def shared_blocks(layout: PixelLayout, y: dict, problem: Problem):
    """The Gauss–Newton blocks of the shared variables g: C = J_gᵀJ_g (G × G), the coupling
    columns J_pixᵀ J_g (G, F, H, W) and J_gᵀ r — by G JVPs of the residuals (one per shared
    scalar) and G VJPs of their pixel part, each under ``lax.map`` (J_g is K·H·W × G)."""
    names = shared_names(layout, y)
    g0, unravel = ravel_pytree({n: y[n] for n in names})
    pix = {n: y[n] for n in layout.names}
    r, vjp_pix = jax.vjp(lambda p: _flat_residuals({**p, **unravel(g0)}, problem), pix)
    basis = jnp.eye(g0.size, dtype=g0.dtype)
    jg = jax.lax.map(lambda e: jax.jvp(lambda g: _flat_residuals({**pix, **unravel(g)}, problem), (g0,), (e,))[1], basis)
    coupling = jax.lax.map(lambda t: layout.stack(vjp_pix(t)[0]), jg) * problem.mask
    return coupling, jg @ jg.T, jg @ r


def _split_prior(layout, y, problem):
    """Prior residuals split into local ones (a stencil) and global ones (low rank)."""
    names = tuple(y)
    params0 = to_physical({**problem.init_raw, **y}, problem)
    kinds = tuple(k for k, _ in prior_terms(params0, problem, names))

    def fn(yy, want_global):
        params = to_physical({**problem.init_raw, **yy}, problem)
        return tuple(r for k, r in prior_terms(params, problem, names) if (k == "global") == want_global)

    return kinds, fn


class StructuredDescent(optx.AbstractDescent):
    """The damped Gauss–Newton step of a depth-map problem, solved by preconditioned CG.

    Once per accepted LM step (``query``) the undamped JᵀJ is assembled as a 5 × 5 stencil of
    F × F blocks by probing the matrix-free product T'BᵀHBT' + J_pᵀJ_p with 25 colours; each
    trial step (``step``) adds Marquardt's damping λ·diag(JᵀJ) and runs CG on the stencil,
    preconditioned by block Jacobi or a multigrid V-cycle built from it by Galerkin products.

    ``problem`` is the :class:`~sfs_jax.energy.Problem`; ``layout`` the free pixel fields;
    ``lambda0`` scales the damping (λ = lambda0/step size); ``cg_steps``, ``cg_rtol`` bound the
    inner solve; ``multigrid`` the most coarse levels (0: block Jacobi only)."""

    problem: Problem
    layout: PixelLayout
    lambda0: float = 1e-3
    cg_steps: int = eqx.field(static=True, default=30)
    cg_rtol: float = 1e-3
    multigrid: int = eqx.field(static=True, default=6)

    def init(self, y, f_info_struct):
        hw = self.problem.mask.shape
        F = self.layout.num_fields
        dt = jax.tree.leaves(y)[0].dtype
        m = self._num_global(y)
        G = self._num_shared(y)
        return _StructuredState(
            y=y,
            grad=jax.tree.map(jnp.zeros_like, y),
            stencil=jnp.zeros((25, F, F) + hw, dt),
            global_rows=jnp.zeros((m, F) + hw, dt),
            coupling=jnp.zeros((G, F) + hw, dt),
            shared_block=jnp.zeros((G, G), dt),
            shared_grad=jnp.zeros((G,), dt),
        )

    def _num_shared(self, y):
        return sum(int(np.size(y[n])) for n in shared_names(self.layout, y))

    def _damped(self, S, lam):
        """S + λ·diag(S) (Marquardt), the diagonal floored where no image constrains a pixel."""
        mask = self.problem.mask
        dt = S.dtype
        F = S.shape[1]
        diag = jnp.moveaxis(jnp.diagonal(S[12], axis1=0, axis2=1), -1, 0)  # (F, H, W)
        scale = jnp.sum(jnp.where(mask, diag, 0.0), axis=(1, 2)) / jnp.maximum(jnp.sum(mask), 1)
        dfloor = jnp.maximum(diag, 1e-4 * scale[:, None, None] + jnp.finfo(dt).tiny ** 0.5)
        damp = (lam + 1e-7) * dfloor * mask.astype(dt)
        return S.at[12].add(jnp.eye(F, dtype=dt)[:, :, None, None] * damp[None])

    def _num_global(self, y):
        y = {n: y[n] for n in self.layout.names}
        _, fn = _split_prior(self.layout, y, self.problem)
        out = jax.eval_shape(lambda yy: fn(yy, True), y)
        return sum(int(np.prod(o.shape)) for o in out)

    def _tprime(self, y):
        return {n: _phys_derivative(n, y[n], self.problem) for n in self.layout.names}

    def query(self, y, f_info, state):
        problem, layout = self.problem, self.layout
        shared = {n: y[n] for n in shared_names(layout, y)}
        if shared:
            # the pixel blocks at the current shared values (held in the template)
            coupling, C, gg = shared_blocks(layout, y, problem)
            problem = eqx.tree_at(lambda p: p.init_raw, problem, {**problem.init_raw, **shared})
            pix = {n: y[n] for n in layout.names}
            st = eqx.tree_at(lambda d: d.problem, self, problem).query(pix, f_info, state)
            _, unravel = ravel_pytree(shared)
            return _StructuredState(y=y, grad={**st.grad, **unravel(gg)}, stencil=st.stencil, global_rows=st.global_rows,
                                    coupling=coupling, shared_block=C, shared_grad=gg)
        mask = problem.mask
        tprime = self._tprime(y)
        dg_dz = differenced_derivative(y, problem)
        H, b = gauss_newton_blocks(layout, y, problem)
        local = lambda d: _local_tangent(layout, d, mask, dg_dz)  # noqa: E731
        zeros = {n: jnp.zeros_like(y[n]) for n in layout.names}
        local_t = jax.linear_transpose(local, zeros)
        back = local_t(b)[0]
        grad = {n: back[n] * tprime[n] for n in layout.names}
        kinds, pfn = _split_prior(layout, y, problem)
        lin_l = lin_lt = None
        if any(k != "global" for k in kinds):
            res_l, lin_l = jax.linearize(lambda yy: pfn(yy, False), y)
            lin_lt = jax.linear_transpose(lin_l, y)
            gl = lin_lt(res_l)[0]
            grad = {n: grad[n] + gl[n] for n in grad}
        m = self._num_global(y)
        rows = state.global_rows
        if m:
            res_g, vjp_g = jax.vjp(lambda yy: jnp.concatenate([jnp.ravel(r) for r in pfn(yy, True)]), y)
            jg = jax.vmap(lambda e: vjp_g(e)[0])(jnp.eye(m, dtype=res_g.dtype))
            rows = jax.vmap(layout.stack)(jg) * mask
            grad = {n: grad[n] + jnp.tensordot(res_g, jg[n], 1) for n in grad}

        S = data_stencil(layout, H, tprime, dg_dz, mask)
        if lin_l is not None:
            local_kinds = tuple(k for k in kinds if k != "global")
            S = S + prior_stencil(layout, lin_l, local_kinds, y, mask.shape, H.dtype)
        S = S * stencil_mask(mask.astype(H.dtype))
        grad = {n: jnp.where(mask if grad[n].ndim == 2 else mask[..., None], grad[n], 0.0) for n in grad}
        return _StructuredState(y=y, grad=grad, stencil=S, global_rows=rows,
                                coupling=state.coupling, shared_block=state.shared_block,
                                shared_grad=state.shared_grad)

    def step(self, step_size, state):
        problem, layout = self.problem, self.layout
        y, S = state.y, state.stencil
        mask = problem.mask
        dt = S.dtype
        eps = jnp.finfo(dt).eps
        pred = step_size > eps
        lam = jnp.where(pred, self.lambda0 / jnp.where(pred, step_size, 1.0), 1.0 / eps)
        fmask = mask.astype(dt)
        Sd = self._damped(S, lam)
        rows = state.global_rows
        fields = local_fields(layout, problem)
        elim = None
        if fields is not None:
            # the albedo (and specular map) eliminated per pixel; the global prior rows (the
            # depth gauge) touch the depth alone
            elim = Elimination(Sd, fields, mask)
            Sd, rows = elim.stencil, rows[:, np.asarray(fields[0])]

        def matvec(x):
            out = apply_stencil(Sd, x * fmask)
            if rows.shape[0]:
                out = out + jnp.tensordot(jnp.tensordot(rows, x, axes=3), rows, axes=1)
            return out * fmask

        inv_center = block_inverse(Sd[12], mask)
        if self.multigrid:
            # coarse grids of this trial's own damped operator: a hierarchy built at another
            # (larger) λ over-damps the least observed modes, which CG then leaves unconverged
            hierarchy = build_hierarchy(Sd, mask, num_coarse_levels(mask.shape, self.multigrid),
                                        fine_inv=inv_center)

            def precond(r):
                return v_cycle(hierarchy, Sd, inv_center, mask, r) * fmask
        else:

            def precond(r):
                return apply_blocks(inv_center, r) * fmask


        def solve(b):
            """A⁻¹ b for the damped pixel block (truncated CG on the depth's reduced system)."""
            if elim is None:
                return pcg(matvec, b, precond, self.cg_steps, self.cg_rtol)[0]
            xz, _ = pcg(matvec, elim.reduce(b) * fmask, precond, self.cg_steps, self.cg_rtol)
            return elim.back(b, xz) * fmask

        rhs = -layout.stack(state.grad) * fmask
        G = state.shared_block.shape[0]
        if not G:
            return layout.unstack(solve(rhs), y), optx.RESULTS.successful
        # shared variables g by the Schur complement of the pixel block A:
        #   [A B; Bᵀ C] [δp; δg] = -[∇p; ∇g],  (C − BᵀA⁻¹B) δg = −∇g − Bᵀδ0,  δp = δ0 − A⁻¹B δg
        # with δ0 = −A⁻¹∇p; the G + 1 solves by one batched CG
        B = state.coupling
        sol = jax.vmap(solve)(jnp.concatenate([rhs[None], B * fmask], axis=0))
        delta0, X = sol[0], sol[1:]
        Cd = _damped_dense(state.shared_block, lam)
        schur = Cd - jnp.tensordot(B, X, axes=((1, 2, 3), (1, 2, 3)))
        schur = 0.5 * (schur + schur.T)
        dg = jnp.linalg.solve(schur, -state.shared_grad - jnp.tensordot(B, delta0, axes=3))
        delta = delta0 - jnp.tensordot(dg, X, axes=1)
        names = shared_names(layout, y)
        _, unravel = ravel_pytree({n: y[n] for n in names})
        return {**layout.unstack(delta, y), **unravel(dg)}, optx.RESULTS.successful


def _damped_dense(C, lam):
    """C + λ·diag(C) for the shared variables' block, the diagonal floored like the pixels'
    (a shared value no residual sees, e.g. a gauge-anchored gain, gets a step of 0)."""
    d = jnp.diagonal(C)
    floor = 1e-4 * jnp.mean(d) + jnp.finfo(C.dtype).tiny ** 0.5
    return C + jnp.diag((lam + 1e-7) * jnp.maximum(d, floor))


def _quiet(**kwargs):
    """No per-step printing (a module-level function, so solvers compare equal and jit caches hit)."""


class StructuredLevenbergMarquardt(optx.AbstractGaussNewton):
    """optimistix's Gauss–Newton loop with the structured damped step and a trust-region
    search that lowers λ quickly after good steps."""

    rtol: float
    atol: float
    norm: Callable
    descent: StructuredDescent
    search: optx.ClassicalTrustRegion
    verbose: Callable

    def __init__(self, problem, layout, rtol=1e-5, atol=1e-6, lambda0=1e-3, cg_steps=20, cg_rtol=3e-3,
                 multigrid=6, verbose=None, norm=optx.rms_norm):
        self.rtol, self.atol, self.norm = rtol, atol, norm
        self.descent = StructuredDescent(problem, layout, lambda0, cg_steps, cg_rtol, multigrid)
        self.search = optx.ClassicalTrustRegion(high_cutoff=0.5, low_cutoff=0.01, high_constant=4.0, low_constant=0.25)
        self.verbose = verbose if verbose is not None else _quiet

    def step(self, fn, y, args, options, state, tags):
        """optimistix's step, and a stop once an accepted step is small in y alone.

        optimistix stops when the step *and* each residual's change are within
        ``atol + rtol·|·|``; scipy's TRF (and MINPACK) stop when either is.  The residual test
        is absolute per residual: once a fit reaches the floor of its residuals (discretisation,
        float32 rounding) they keep moving by ~atol per step while the cost creeps down 2–4 %
        per step, and a 512² depth fit whose error was final by step 10 ran 34 steps."""
        y_new, new_state, aux = super().step(fn, y, args, options, state, tags)
        accepted = new_state.num_accepted_steps > state.num_accepted_steps
        moved = self.norm(jax.tree.map(lambda a, b, r: jnp.abs(a - b) / (self.atol + self.rtol * jnp.abs(r)), y_new, y,
                                       self._step_scale(y_new)))
        small = accepted & ~state.first_step & (moved < 1)  # the first step only evaluates y
        new_state = eqx.tree_at(lambda s: s.terminate, new_state, new_state.terminate | small)
        return y_new, new_state, aux

    def _step_scale(self, y):
        """What rtol scales in the step test: y, with a depth measured from z₀ (u near 0) as
        log z = u + log z₀, so it is the test log z gets."""
        ref = self.descent.problem.depth_ref
        if ref is None or "depth" not in y:
            return y
        z0 = ref[0]
        return {**y, "depth": y["depth"] + jnp.log(jnp.where(z0 > 0, z0, 1.0))}
