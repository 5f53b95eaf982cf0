"""The undamped JᵀJ of a depth-map problem as a 5 × 5 stencil of F × F blocks (25, F, F, H, W):
the data term T'BᵀHBT' in closed form from the per-pixel blocks H, the local priors J_pᵀJ_p by
probing with a 2 × 2 colouring of the grid."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ...model.geometry import pair_links
from ..multigrid import OFFSETS, shift_plane
from .layout import PixelLayout

__all__ = ["data_stencil", "difference_weights", "local_entries", "prior_stencil"]


def difference_weights(mask, du: int, dv: int, cut=None):
    """Weights (w₋, w₀, w₊) of :func:`~sfs_jax.model.geometry.depth_gradients` along (du, dv) per pixel:
    g_u(i) = w₋ g(i−e) + w₀ g(i) + w₊ g(i+e) — central inside the mask, one-sided at its borders
    and at the ``cut`` pairs."""
    fwd, bwd = pair_links(mask, du, dv, cut)
    central = fwd & bwd
    one_f, one_b = fwd & ~bwd, bwd & ~fwd
    f = lambda c: c.astype(jnp.float32)  # noqa: E731
    w_minus = -0.5 * f(central) - f(one_b)
    w_zero = -f(one_f) + f(one_b)
    w_plus = 0.5 * f(central) + f(one_f)
    return w_minus, w_zero, w_plus


def local_entries(layout: PixelLayout, tprime: dict, dg_dz, mask, cuts=None):
    """B·T' as sparse entries (p, f, offset, coefficient plane): q_p(i) = Σ c(i)·x_f(i + offset)
    over the entries, for the local quantities q = (z, g_u, g_v, albedo…, specular) and the
    free raw fields x (the chain rule of :func:`~.layout.local_tangent` written out)."""
    entries, p, f = [], 0, 0
    for n in layout.names:
        if n == "depth":
            t = tprime[n]
            e = t * dg_dz
            entries.append((0, f, (0, 0), t))
            for comp, (du, dv), cut in zip((1, 2), ((1, 0), (0, 1)), (None, None) if cuts is None else cuts):
                wm, w0, wp = difference_weights(mask, du, dv, cut)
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


def data_stencil(layout: PixelLayout, H, tprime: dict, dg_dz, mask, cuts=None):
    """The 5 × 5 stencil of T'BᵀHBT' in closed form: row pixel j = i + o, column j + (o' − o),
    value c(i)·H_i[p, p']·c'(i), over pairs of :func:`local_entries`.

    The entries are grouped by (offset, field): D_g[p] = Σ c over the group's entries of
    quantity p, so the products are two whole-array contractions, T_gg' = Σ_pp' D_g[p] H[p, p']
    D_g'[p'] (one per pair of groups, not per pair of entries), shifted once per offset and
    added into the stencil's slots (a quarter of the program the entry pairs made)."""
    F, P = layout.num_fields, H.shape[0]
    entries = local_entries(layout, tprime, dg_dz, mask, cuts)
    groups = list(dict.fromkeys((o, f) for _, f, o, _ in entries))  # (offset, field), in order
    planes = {}
    for p, f, o, c in entries:
        k = (groups.index((o, f)), p)
        planes[k] = planes[k] + c if k in planes else c
    zero = jnp.zeros(mask.shape, H.dtype)
    D = jnp.stack([jnp.stack([planes.get((g, p), zero) for p in range(P)]) for g in range(len(groups))])
    DH = jnp.sum(D[:, :, None] * H[None], axis=1)  # (G, P, H, W): Σ_p D_g[p] H[p, p']
    T = jnp.sum(DH[:, None] * D[None], axis=2)  # (G, G, H, W)
    # the value at i lands on the row pixel j = i + o of the row group's offset o
    order, shifted = [], []
    for o in dict.fromkeys(o for o, _ in groups):
        rows = [g for g, (og, _) in enumerate(groups) if og == o]
        order += rows
        shifted.append(shift_plane(T[np.asarray(rows)], -o[0], -o[1]))
    slot, f_row, f_col = [], [], []
    for g in order:
        o, f = groups[g]
        for o2, f2 in groups:
            slot.append(OFFSETS.index((o2[0] - o[0], o2[1] - o[1])))
            f_row.append(f)
            f_col.append(f2)
    S = jnp.zeros((25, F, F) + mask.shape, H.dtype)
    idx = tuple(np.asarray(a) for a in (slot, f_row, f_col))
    return S.at[idx].add(jnp.concatenate(shifted).reshape((-1,) + mask.shape))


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
