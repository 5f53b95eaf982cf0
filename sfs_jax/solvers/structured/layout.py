"""The pixel fields' layout and the per-pixel Gauss–Newton blocks.

Each image residual at pixel i depends only on the pixel's *local quantities*
q_i = (z_i, ∂z/∂u_i, ∂z/∂v_i, a_i, s_i), and q = B·x is linear in the pixel fields x, so the data
term's Gauss–Newton matrix is T' Bᵀ H B T' with H_i = Σ_k J_{q,ki}ᵀ J_{q,ki} (P × P per pixel)
and T' the derivative of the raw → physical reparameterisation.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from ...energy import Problem, data_residuals_local, depth_from_raw, depth_local_quantities, to_physical
from ...model.geometry import depth_gradients

__all__ = [
    "PixelLayout",
    "differenced_derivative",
    "gauss_newton_blocks",
    "local_data_fn",
    "local_tangent",
    "phys_derivative",
    "shared_names",
]


class PixelLayout(eqx.Module):
    """Which pixel fields are free and how they are laid out as channels: static structure,
    the same for every problem of one model (a hyperparameter of the structured solver).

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


def shared_names(layout: PixelLayout, y: dict) -> tuple:
    """The free variables that are not pixel fields (lights, global material, gains)."""
    return tuple(n for n in y if n not in layout.names)


def phys_derivative(name, raw, problem: Problem):
    """d(physical)/d(raw) of one pixel field, elementwise."""
    if name == "depth":  # z = z₀·e^u or e^u: dz/du = z
        return depth_from_raw(raw, problem) if problem.log_depth else jnp.ones_like(raw)
    if name == "albedo":
        return jnp.exp(raw)
    if name == "specular":
        return jax.nn.sigmoid(raw)
    raise ValueError(name)


def local_tangent(layout: PixelLayout, dphys: dict, mask, dg_dz, cuts=None):
    """q̇ = B·ẋ: local-quantity tangents (P, H, W) from physical field tangents; ``dg_dz`` is
    the derivative of the differenced field (1/z or z) with respect to z."""
    parts = []
    for n in layout.names:
        x = dphys[n]
        if n == "depth":
            zu, zv = depth_gradients(x * dg_dz, mask, cuts)
            parts += [x[None], zu[None], zv[None]]
        else:
            parts.append(jnp.moveaxis(x, -1, 0) if x.ndim == 3 else x[None])
    return jnp.concatenate(parts, axis=0)


def local_data_fn(layout: PixelLayout, y: dict, problem: Problem):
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
    fn, q0 = local_data_fn(layout, y, problem)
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


def differenced_derivative(y: dict, problem: Problem):
    """d(differenced field)/dz at the current depth: 1 orthographic, -1/z² perspective."""
    z = to_physical({**problem.init_raw, **y}, problem).depth
    if problem.camera.orthographic:
        return jnp.ones_like(z)
    return -1.0 / (z * z)
