"""Cast shadows of a depth map: screen-space marching towards each light."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..model.lights import num_lights
from .surfaces import camera_rays

__all__ = ["cast_shadows"]


def _light_list(lights):
    k = num_lights(lights)
    return [jax.tree.map(lambda x: x[k_] if jnp.ndim(x) > 0 else x, lights) for k_ in range(k)]


def _project(camera, points):
    """Camera-frame points (..., 3) to pixel coordinates (u, v), float64."""
    if camera.orthographic:
        s = float(camera.scale)
        return points[..., 0] / s + float(camera.cx), points[..., 1] / s + float(camera.cy)
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = points[..., 0] / points[..., 2], points[..., 1] / points[..., 2]
    if not camera.distortion.is_identity:
        x, y = (np.asarray(a, np.float64) for a in camera.distortion.apply(x, y))
    return float(camera.fx) * x + float(camera.cx), float(camera.fy) * y + float(camera.cy)


def _sample_depth(depth, mask, u, v):
    """Bilinear depth at (u, v) from in-mask pixels only, and whether the nearest pixel is in the
    mask (only such samples can be occluded)."""
    h, w = depth.shape
    ok = np.isfinite(u) & np.isfinite(v) & (u > -0.5) & (u < w - 0.5) & (v > -0.5) & (v < h - 0.5)
    uc, vc = np.where(ok, u, 0.0), np.where(ok, v, 0.0)
    near = mask[np.clip(np.rint(vc).astype(int), 0, h - 1), np.clip(np.rint(uc).astype(int), 0, w - 1)]
    u0 = np.clip(np.floor(uc).astype(int), 0, w - 1)
    v0 = np.clip(np.floor(vc).astype(int), 0, h - 1)
    u1, v1 = np.minimum(u0 + 1, w - 1), np.minimum(v0 + 1, h - 1)
    fu, fv = np.clip(uc - u0, 0, 1), np.clip(vc - v0, 0, 1)
    num, den = np.zeros_like(uc), np.zeros_like(uc)
    for vv, uu, wt in (
        (v0, u0, (1 - fu) * (1 - fv)),
        (v0, u1, fu * (1 - fv)),
        (v1, u0, (1 - fu) * fv),
        (v1, u1, fu * fv),
    ):
        m = mask[vv, uu] * wt
        num += m * depth[vv, uu]
        den += m
    return num / np.maximum(den, 1e-300), ok & near & (den > 0)


def cast_shadows(camera, depth, mask, lights, steps: int = 64, tolerance_px: float = 1.0, skip_px: float = 1.0):
    """Cast-shadow visibility (K, H, W) in {0, 1} by marching the depth map towards each light.

    For each masked pixel X the segment to the light (to its centre for area lights; for
    directional lights a segment long enough to leave the object's depth range) is sampled at
    ``steps`` points; each sample S is projected into the image and compared with the depth map
    there (bilinear over in-mask pixels).  S is occluded when the surface is in front of it by
    more than ``tolerance_px`` pixel footprints (z/fx perspective, the pixel size orthographic):
    the depth map is taken as the front of a solid.  Samples within ``skip_px`` pixels of X's own
    pixel, outside the image or the mask, or behind the camera are never occluded, so occluders
    out of view cast no shadow, and the found shadow is the true one thinned by about
    ``tolerance_px`` pixels at its edges.  Attached shadows (n·l < 0) mostly come out occluded
    too (all of them once the ray dips deeper than the tolerance), which changes nothing since
    the shading is 0 there.
    """
    depth = np.asarray(depth, np.float64)
    mask = np.asarray(mask, bool)
    h, w = depth.shape
    o, d = camera_rays(camera, h, w)
    X = o + depth[..., None] * d
    zmin, zmax = float(depth[mask].min()), float(depth[mask].max())
    footprint = float(camera.scale) if camera.orthographic else 1.0 / float(camera.fx)
    s = np.linspace(0.0, 1.0, steps + 2)[1:-1]
    v0, u0 = np.mgrid[0:h, 0:w].astype(np.float64)
    out = []
    for light in _light_list(lights):
        if hasattr(light, "position"):
            end = np.broadcast_to(np.asarray(light.position, np.float64), X.shape)
        else:
            l = np.asarray(light.specular_source(jnp.asarray(X))[0], np.float64)
            length = min(2.0 * (zmax - zmin + zmax * 0.1) / max(-float(np.min(l[..., 2])), 0.1), 4.0 * zmax)
            end = X + length * l
        S = X[..., None, :] + s[:, None] * (end - X)[..., None, :]  # (H, W, N, 3)
        u, v = _project(camera, S)
        z_map, can = _sample_depth(depth, mask, u, v)
        scale = z_map * footprint if not camera.orthographic else footprint
        far = (u - u0[..., None]) ** 2 + (v - v0[..., None]) ** 2 > skip_px**2
        occluded = can & far & (S[..., 2] > 0) & (S[..., 2] - z_map > tolerance_px * scale)
        out.append(np.where(mask, ~occluded.any(-1), True))
    return np.stack(out).astype(np.float64)
