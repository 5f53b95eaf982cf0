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

is solved by conjugate gradients preconditioned with the exact per-pixel diagonal blocks of
JᵀJ (found by probing with a 3×3 colouring of the grid: same-coloured pixels' stencils do not
overlap) and, for depth, optionally a geometric multigrid V-cycle (:mod:`.multigrid`).

:class:`StructuredDescent` is an optimistix descent, so :class:`StructuredLevenbergMarquardt`
is optimistix's Gauss–Newton loop (its trust-region search and termination) with this step.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from equinox.internal import ω
from jaxtyping import Array

from ..energy import PIXEL_FIELDS, Problem, data_residuals_local, local_quantities, prior_terms, to_physical
from ..geometry import depth_gradients, shift
from .multigrid import build_hierarchy, v_cycle


def num_coarse_levels(shape, max_levels: int, coarsest: int = 8) -> int:
    """Coarse grids to build: halve until the grid is about ``coarsest`` pixels across."""
    n, k = min(shape), 0
    while n > coarsest and k < max_levels:
        n, k = (n + 1) // 2, k + 1
    return k

__all__ = ["PixelLayout", "StructuredDescent", "StructuredLevenbergMarquardt", "pcg", "gauss_newton_blocks"]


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
        """dict of fields → (H, W, F)."""
        parts = []
        for n in self.names:
            x = tree[n]
            parts.append(x if x.ndim == 3 else x[..., None])
        return jnp.concatenate(parts, axis=-1)

    def unstack(self, x, like: dict):
        out, i = {}, 0
        for n in self.names:
            c = self.channels(n)
            out[n] = x[..., i : i + c] if like[n].ndim == 3 else x[..., i]
            i += c
        return out


def _phys_derivative(name, raw, problem: Problem):
    """d(physical)/d(raw) of one pixel field, elementwise."""
    if name == "depth":
        return jnp.exp(raw) if problem.log_depth else jnp.ones_like(raw)
    if name == "albedo":
        return jnp.exp(raw)
    if name == "specular":
        return jax.nn.sigmoid(raw)
    raise ValueError(name)


def _local_tangent(layout: PixelLayout, dphys: dict, mask, dg_dz):
    """q̇ = B·ẋ: local-quantity tangents (H, W, P) from physical field tangents; ``dg_dz`` is
    the derivative of the differenced field (1/z or z) with respect to z."""
    parts = []
    for n in layout.names:
        x = dphys[n]
        if n == "depth":
            zu, zv = depth_gradients(x * dg_dz, mask)
            parts += [x[..., None], zu[..., None], zv[..., None]]
        else:
            parts.append(x if x.ndim == 3 else x[..., None])
    return jnp.concatenate(parts, axis=-1)


# --------------------------------------------------------------------------- Gauss–Newton pieces


def _data_fn(layout: PixelLayout, y: dict, problem: Problem):
    """Data residuals as a function of the local quantities q (H, W, P), plus q at y."""
    raw = {**problem.init_raw, **y}
    params = to_physical(raw, problem)
    z, zu, zv = local_quantities(params.depth, problem.mask, problem.camera)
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
    """Per-pixel H = Σ_k J_qᵀ J_q (H, W, P, P) and b = Σ_k J_qᵀ r (H, W, P)."""
    fn, q0 = _data_fn(layout, y, problem)
    r, lin = jax.linearize(fn, q0)
    p = q0.shape[-1]
    basis = jnp.eye(p, dtype=q0.dtype)[:, None, None, :] * jnp.ones_like(q0)[None]
    jq = jax.vmap(lin)(basis)  # (P, K, H, W[, C])
    if jq.ndim == 5:  # colour channels are more residuals of the same pixel
        jq = jnp.moveaxis(jq, -1, 1).reshape((p, -1) + jq.shape[3:5])
        r = jnp.moveaxis(r, -1, 0).reshape((-1,) + r.shape[1:3])
    H = jnp.einsum("pkhw,qkhw->hwpq", jq, jq)
    b = jnp.einsum("pkhw,khw->hwp", jq, r)
    return H, b


def _prior_linearisation(layout, y, problem):
    names = tuple(y)

    def fn(yy):
        raw = {**problem.init_raw, **yy}
        params = to_physical(raw, problem)
        return tuple(r for _, r in prior_terms(params, problem, names))

    kinds = tuple(k for k, _ in prior_terms(to_physical({**problem.init_raw, **y}, problem), problem, names))
    if not kinds:
        return kinds, None, None, ()
    res, lin = jax.linearize(fn, y)
    lin_t = jax.linear_transpose(lin, y)
    return kinds, lin, lin_t, res


def _plus_sum(x):
    """x summed over each pixel's 4-neighbourhood and itself (first two axes)."""
    return x + shift(x, 1, 0) + shift(x, -1, 0) + shift(x, 0, 1) + shift(x, 0, -1)


def differenced_derivative(y: dict, problem: Problem):
    """d(differenced field)/dz at the current depth: 1 orthographic, -1/z² perspective."""
    z = to_physical({**problem.init_raw, **y}, problem).depth
    if problem.camera.orthographic:
        return jnp.ones_like(z)
    return -1.0 / (z * z)


def diagonal_blocks(layout: PixelLayout, y: dict, problem: Problem, H, tprime, prior, dg_dz):
    """Exact per-pixel F × F diagonal blocks of JᵀJ, by probing with 9 colours."""
    kinds, lin, _, _ = prior
    mask = problem.mask
    F = layout.num_fields
    hw = mask.shape
    dtype = H.dtype
    eye = jnp.eye(F, dtype=dtype)
    tp = layout.stack(tprime)
    v, u = jnp.meshgrid(jnp.arange(hw[0]), jnp.arange(hw[1]), indexing="ij")

    def local(t):
        return _local_tangent(layout, layout.unstack(t * tp, y), mask, dg_dz)

    def colour(blocks, c):
        cm = (u % 3 == c % 3) & (v % 3 == c // 3)
        ind = (cm & mask).astype(dtype)
        # F tangents, each one field channel set on this colour's pixels
        tangents = eye[:, None, None, :] * ind[None, :, :, None]  # (F, H, W, F)
        qd = jax.vmap(local)(tangents)  # (F, H, W, P)
        acc = _plus_sum(jnp.einsum("fhwp,hwpq,ghwq->hwfg", qd, H, qd))
        if lin is not None:
            outs = jax.vmap(lambda t: lin(layout.unstack(t, y)))(tangents)
            for kind, o in zip(kinds, outs):
                if kind == "global":  # negligible on the diagonal
                    continue
                o = o.reshape(o.shape[:3] + (-1,))
                e = jnp.einsum("fhwc,ghwc->hwfg", o, o)
                if kind == "right":
                    acc = acc + e + shift(e, -1, 0)
                elif kind == "down":
                    acc = acc + e + shift(e, 0, -1)
                else:
                    acc = acc + e
        return jnp.where(cm[..., None, None], acc, blocks), None

    return jax.lax.scan(colour, jnp.zeros(hw + (F, F), dtype), jnp.arange(9))[0]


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


# --------------------------------------------------------------------------- descent


class _StructuredState(eqx.Module):
    y: dict
    grad: dict
    H: Array
    blocks: Array
    tprime: dict
    dg_dz: Array
    cg_steps: Array


class StructuredDescent(optx.AbstractDescent):
    """The damped Gauss–Newton step of a depth-map problem, solved by block-preconditioned CG.

    ``problem`` is the :class:`~sfs_jax.energy.Problem`; ``layout`` the free pixel fields.
    ``lambda0`` scales Marquardt's damping (λ = lambda0/step size); ``cg_steps`` and
    ``cg_rtol`` bound the inner solve; ``multigrid`` levels (0: block-Jacobi only)."""

    problem: Problem
    layout: PixelLayout
    lambda0: float = 1e-3
    cg_steps: int = eqx.field(static=True, default=50)
    cg_rtol: float = 1e-3
    multigrid: int = eqx.field(static=True, default=0)

    def init(self, y, f_info_struct):
        hw = self.problem.mask.shape
        P = sum(3 if n == "depth" else self.layout.channels(n) for n in self.layout.names)
        F = self.layout.num_fields
        dt = jax.tree.leaves(y)[0].dtype
        return _StructuredState(
            y=y,
            grad=jax.tree.map(jnp.zeros_like, y),
            H=jnp.zeros(hw + (P, P), dt),
            blocks=jnp.zeros(hw + (F, F), dt),
            tprime=jax.tree.map(jnp.ones_like, y),
            dg_dz=jnp.ones(hw, dt),
            cg_steps=jnp.array(0),
        )

    def _tprime(self, y):
        return {n: _phys_derivative(n, y[n], self.problem) for n in self.layout.names}

    def _jtj_data(self, v, y, H, tprime, dg_dz):
        """T' Bᵀ H B T' v for field tangents v."""
        mask = self.problem.mask
        dphys = {n: v[n] * tprime[n] for n in self.layout.names}
        qd = _local_tangent(self.layout, dphys, mask, dg_dz)
        hq = jnp.einsum("hwpq,hwq->hwp", H, qd)
        back = jax.linear_transpose(lambda d: _local_tangent(self.layout, d, mask, dg_dz), dphys)(hq)[0]
        return {n: back[n] * tprime[n] for n in self.layout.names}

    def query(self, y, f_info, state):
        problem = self.problem
        tprime = self._tprime(y)
        H, b = gauss_newton_blocks(self.layout, y, problem)
        mask = problem.mask
        dphys_like = {n: jnp.zeros_like(y[n]) for n in self.layout.names}
        dg_dz = differenced_derivative(y, problem)
        back = jax.linear_transpose(lambda d: _local_tangent(self.layout, d, mask, dg_dz), dphys_like)(b)[0]
        grad = {n: back[n] * tprime[n] for n in self.layout.names}
        prior = _prior_linearisation(self.layout, y, problem)
        kinds, lin, lin_t, res = prior
        if lin is not None:
            gp = lin_t(res)[0]
            grad = {n: grad[n] + gp[n] for n in grad}
        blocks = diagonal_blocks(self.layout, y, problem, H, tprime, prior, dg_dz)
        return _StructuredState(y=y, grad=grad, H=H, blocks=blocks, tprime=tprime, dg_dz=dg_dz, cg_steps=state.cg_steps)

    def step(self, step_size, state):
        problem, layout = self.problem, self.layout
        y, H, tprime = state.y, state.H, state.tprime
        mask = problem.mask
        F = layout.num_fields
        eps = jnp.finfo(H.dtype).eps
        pred = step_size > eps
        lam = jnp.where(pred, self.lambda0 / jnp.where(pred, step_size, 1.0), 1.0 / eps)
        blocks = state.blocks
        diag = jnp.diagonal(blocks, axis1=-2, axis2=-1)  # (H, W, F)
        # floor the diagonal (pixels no image constrains) at a small fraction of its scale
        scale = jnp.sum(jnp.where(mask[..., None], diag, 0.0), axis=(0, 1)) / jnp.maximum(jnp.sum(mask), 1)
        dfloor = jnp.maximum(diag, 1e-6 * scale + jnp.finfo(H.dtype).tiny ** 0.5)
        damp = lam * dfloor
        pre = blocks + jnp.eye(F, dtype=H.dtype) * (damp + 1e-6 * dfloor)[..., None, :]
        pre = jnp.where(mask[..., None, None], pre, jnp.eye(F, dtype=H.dtype))
        pre_inv = jnp.linalg.inv(pre)
        fmask = mask[..., None].astype(H.dtype)
        _, lin, _, _ = _prior_linearisation(layout, y, problem)
        if lin is not None:
            lin_t = jax.linear_transpose(lin, y)
        damp_tree = layout.unstack(damp * fmask, y)

        def matvec(v):
            v = {n: jnp.where(mask if v[n].ndim == 2 else mask[..., None], v[n], 0.0) for n in v}
            out = self._jtj_data(v, y, H, tprime, state.dg_dz)
            if lin is not None:
                jp = lin_t(lin(v))[0]
                out = {n: out[n] + jp[n] for n in out}
            out = {n: out[n] + damp_tree[n] * v[n] for n in out}
            return {n: jnp.where(mask if out[n].ndim == 2 else mask[..., None], out[n], 0.0) for n in out}

        if self.multigrid:
            like = y

            def fine_apply(x):
                return layout.stack(matvec(layout.unstack(x, like)))

            levels = num_coarse_levels(mask.shape, self.multigrid)
            hier = build_hierarchy(fine_apply, mask.shape, mask, F, H.dtype, levels)

            def precond(r):
                z = v_cycle(hier, fine_apply, pre_inv, mask, layout.stack(r))
                return layout.unstack(z * fmask, r)
        else:

            def precond(r):
                x = layout.stack(r)
                z = jnp.einsum("hwfg,hwg->hwf", pre_inv, x) * fmask
                return layout.unstack(z, r)

        rhs = {n: -state.grad[n] for n in layout.names}
        delta, k = pcg(matvec, rhs, precond, self.cg_steps, self.cg_rtol)
        return delta, optx.RESULTS.successful


class StructuredLevenbergMarquardt(optx.AbstractGaussNewton):
    """optimistix's Gauss–Newton loop with the structured damped step and a trust-region
    search that lowers λ quickly after good steps."""

    rtol: float
    atol: float
    norm: Callable
    descent: StructuredDescent
    search: optx.ClassicalTrustRegion
    verbose: Callable

    def __init__(self, problem, layout, rtol=1e-6, atol=1e-8, lambda0=1e-3, cg_steps=50, cg_rtol=1e-3,
                 multigrid=0, verbose=None, norm=optx.rms_norm):
        self.rtol, self.atol, self.norm = rtol, atol, norm
        self.descent = StructuredDescent(problem, layout, lambda0, cg_steps, cg_rtol, multigrid)
        self.search = optx.ClassicalTrustRegion(high_cutoff=0.5, low_cutoff=0.01, high_constant=4.0, low_constant=0.25)
        self.verbose = verbose if verbose is not None else (lambda **kw: None)
