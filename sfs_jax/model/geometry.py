"""Depth-map geometry: finite-difference gradients, normals, neighbour distances.

A depth map z (H, W) over a mask becomes points X = z·d (camera.py) and normals
n ∝ -(∂X/∂u × ∂X/∂v), oriented towards the camera (n·X < 0; docs/model.md, Depth to normals).
Gradients are central differences inside the mask and one-sided at image and mask borders, and at
depth discontinuities: ``cuts`` (cut_u, cut_v), bool (H, W), mark the neighbour pairs (i, i + e_u)
and (i, i + e_v) that lie on different surfaces, which no difference spans.
The differences run in NumPy on NumPy arrays (float64 on the host, no JAX dispatch), in JAX
otherwise.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._math import safe_normalize
from .camera import pixel_grid

__all__ = [
    "shift",
    "depth_gradients",
    "normals_from_gradients",
    "normals_from_depth",
    "normals_from_depth_jit",
    "neighbour_distances",
    "pair_links",
    "pixels_at_cuts",
]


def _np(*arrays):
    """The array module of ``arrays``: NumPy when all are NumPy arrays, else jax.numpy."""
    return np if all(isinstance(a, np.ndarray) for a in arrays) else jnp


def shift(x, du: int = 0, dv: int = 0, fill=0):
    """y[v, u] = x[v + dv, u + du] on the first two axes, ``fill`` where that leaves the image."""
    h, w = x.shape[:2]
    pad = [(max(-dv, 0), max(dv, 0)), (max(-du, 0), max(du, 0))] + [(0, 0)] * (x.ndim - 2)
    xp = _np(x).pad(x, pad, constant_values=fill)
    v0, u0 = max(dv, 0), max(du, 0)
    return xp[v0 : v0 + h, u0 : u0 + w]


def pair_links(mask, du: int, dv: int, cut=None):
    """(forward, backward) bool (H, W): whether pixel i is differenced with i + e and with i − e,
    e = (du, dv) — both in the mask and the pair (i, i + e) not cut (``cut[i]``)."""
    fwd = mask & shift(mask, du, dv, False)
    if cut is not None:
        fwd = fwd & ~cut
    return fwd, shift(fwd, -du, -dv, False)


def pixels_at_cuts(cuts, mask):
    """bool (H, W): the pixels of ``mask`` that a cut pair of ``cuts`` (cut_u, cut_v) touches."""
    out = mask & False
    for cut, (du, dv) in zip(cuts, ((1, 0), (0, 1))):
        out = out | cut | shift(cut, -du, -dv, False)
    return out & mask


def _axis_difference(z, mask, du, dv, cut=None):
    """Central difference where both neighbours are linked, one-sided where one is, else 0."""
    fwd_ok, bwd_ok = pair_links(mask, du, dv, cut)
    zf, zb = shift(z, du, dv), shift(z, -du, -dv)
    central = 0.5 * (zf - zb)
    where = _np(z, mask).where
    return where(fwd_ok & bwd_ok, central, where(fwd_ok, zf - z, where(bwd_ok, z - zb, 0.0)))


def depth_gradients(depth, mask=None, cuts=None):
    """(∂z/∂u, ∂z/∂v), each (H, W); a linear function of z for a fixed mask and ``cuts``."""
    if mask is None:
        mask = _np(depth).ones(depth.shape, bool)
    cut_u, cut_v = (None, None) if cuts is None else cuts
    return _axis_difference(depth, mask, 1, 0, cut_u), _axis_difference(depth, mask, 0, 1, cut_v)


def normals_from_gradients(camera, depth, zu, zv):
    """Unit normals from depth and its pixel gradients, per pixel (no neighbours needed).

    Perspective (x = (u-cx)/fx, y = (v-cy)/fy):
        n ∝ (fx z_u, fy z_v, -(z + x fx z_u + y fy z_v))
    which is -(∂X/∂u × ∂X/∂v)·fx·fy/z.  Orthographic (pixel size s): n ∝ (z_u, z_v, -s).
    A fronto-parallel plane gives n = (0, 0, -1); n·X < 0 for every z > 0.
    """
    if camera.orthographic:
        m = jnp.stack([zu, zv, -camera.scale * jnp.ones_like(zu)], axis=-1)
        return safe_normalize(m, fallback=jnp.array([0.0, 0.0, -1.0]))
    h, w = depth.shape[-2:]
    u, v = pixel_grid(h, w, depth.dtype)
    x, y = (u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy
    a, b = camera.fx * zu, camera.fy * zv
    m = jnp.stack([a, b, -(depth + x * a + y * b)], axis=-1)
    return safe_normalize(m, fallback=jnp.array([0.0, 0.0, -1.0]))


def safe_reciprocal(z):
    """1/z, with 0 (and a zero derivative) where z = 0 (pixels that carry no depth)."""
    ok = z != 0
    where = _np(z).where
    return where(ok, 1.0 / where(ok, z, 1.0), 0.0)


def normals_from_depth(camera, depth, mask=None, cuts=None):
    """Unit normals (H, W, 3) of a depth map, oriented towards the camera.

    Perspective: the differences are those of the inverse depth w = 1/z, converted by
    z_u = -z²·w_u.  For a plane n·X = c, w = n·d/c is linear in (u, v), so its central *and*
    one-sided differences are exact and planes get exact normals up to the mask borders
    (differences of z itself are off by O(1/f) there).  Orthographic: differences of z, which
    is linear in (u, v) for a plane.  ``cuts``: the pairs no difference spans (module docstring).
    """
    if camera.orthographic:
        zu, zv = depth_gradients(depth, mask, cuts)
    else:
        wu, wv = depth_gradients(safe_reciprocal(depth), mask, cuts)
        zu, zv = -wu * depth**2, -wv * depth**2
    return normals_from_gradients(camera, depth, zu, zv)


#: :func:`normals_from_depth` of JAX arrays as one compiled program, for callers outside a jit
#: (a fit's outputs and metrics): op by op, its ~200 shifts and products took 4.9 s on the
#: first call at 64²
normals_from_depth_jit = eqx.filter_jit(normals_from_depth)


def neighbour_distances(points, mask, cuts=None):
    """Distances d_ji = |X_j - X_i| to the right (u+1) and lower (v+1) neighbours, (H, W) each,
    with ``inf`` where the pair is not inside the mask or is cut (so weights 1/d vanish there)."""
    out = []
    for (du, dv), cut in zip(((1, 0), (0, 1)), (None, None) if cuts is None else cuts):
        ok = pair_links(mask, du, dv, cut)[0]
        diff = shift(points, du, dv) - points
        d = jnp.sqrt(jnp.where(ok, jnp.sum(diff * diff, -1), 1.0))
        out.append(jnp.where(ok, d, jnp.inf))
    return tuple(out)
