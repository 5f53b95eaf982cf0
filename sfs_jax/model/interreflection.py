"""One-bounce interreflection between the surface patches of a depth map (Nayar, Ikeuchi and
Kanade 1991), within a bounded window (docs/model.md, Rendering: interreflection).

Each pixel j is a Lambertian patch of area A_j = z_j² / (f_x f_y |n_j·d_j|) (d_j = (x, y, 1) its
ray) that sends its direct radiance L_j (the direct image) to every patch i it sees.  The light
patch i reflects from it is

    G_i = ρ_i Σ_{j ∈ window(i), j ≠ i} V_ij L_j max(n_i·ω_ij, 0) max(-n_j·ω_ij, 0) A_j / (π r_ij² + A_j)

with r_ij = |X_j - X_i| and ω_ij = (X_j - X_i) / (r_ij² + A_j/π)^½: the point-to-disc form
factor, whose direction is blurred over the disc (radius² A_j/π) so that it is smooth and 0 at
r = 0 (coincident patches), times ρ_i (the 1/π of a Lambertian reflection and the π of the
hemisphere cancel).  V_ij is a soft heightfield visibility test: the segment X_i X_j must stay
in front of the depth map at ``samples`` points between the two pixels.  Pure JAX, jit-able and
differentiable (the offsets are a ``lax.scan``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import InputError
from .camera import backproject
from .geometry import normals_from_depth

__all__ = ["patch_areas", "window_offsets", "one_bounce", "interreflection_from_depth"]

#: added to r² (in units of the mean patch area) so that ω and its derivative stay finite at r = 0
_R2_FLOOR = 1e-12


def patch_areas(camera, depth, normals, min_cos: float = 0.05):
    """A = z² / (f_x f_y |n·d|) (pinhole) or s² / |n_z| (orthographic): the surface area a pixel
    sees; |n·d| / |d| is clamped below by ``min_cos`` (docs/model.md, Rendering: interreflection)."""
    if camera.orthographic:
        cos = jnp.maximum(jnp.abs(normals[..., 2]), min_cos)
        return camera.scale**2 / cos
    h, w = depth.shape
    d = camera.rays(h, w).astype(depth.dtype)
    norm = jnp.linalg.norm(d, axis=-1)
    cos = jnp.maximum(jnp.abs(jnp.sum(normals * d, -1)) / norm, min_cos)
    return depth**2 * norm / (camera.fx * camera.fy * cos)


def window_offsets(radius: int):
    """Pixel offsets (du, dv) with 0 < du² + dv² ≤ radius²: the patches one patch exchanges light with."""
    if radius < 1:
        raise InputError(f"interreflection window radius must be ≥ 1 pixel, got {radius}")
    r = np.arange(-radius, radius + 1)
    du, dv = np.meshgrid(r, r)
    du, dv = du.ravel(), dv.ravel()
    keep = (du**2 + dv**2 <= radius**2) & ((du != 0) | (dv != 0))
    return np.stack([du[keep], dv[keep]], -1)  # static geometry (numpy): concrete under jit


def _take(padded, radius, du, dv, h, w):
    """padded[radius + dv : radius + dv + h, radius + du : radius + du + w] (traced offsets)."""
    start = (radius + dv, radius + du) + (0,) * (padded.ndim - 2)
    return jax.lax.dynamic_slice(padded, start, (h, w) + padded.shape[2:])


def one_bounce(points, normals, areas, albedo, radiance, mask, radius: int = 8, samples: int = 3, softness=None):
    """The one-bounce global light G (K, H, W) of the direct radiance ``radiance`` (K, H, W)
    leaving the patches ``points`` (H, W, 3), ``normals`` (H, W, 3, facing the camera), ``areas``
    (H, W), reflected with ``albedo`` (scalar or (H, W)), between pixels of ``mask`` at most
    ``radius`` pixels apart (docs/model.md, Rendering: interreflection).  ``samples`` points of
    each segment are tested against the depth map (0: no occlusion test); ``softness``: the
    depth tolerance of that test (default: the mean patch size).  Zero outside the mask."""
    h, w = mask.shape
    dtype = jnp.result_type(points, normals, areas, radiance)
    points, normals, areas, radiance = (jnp.asarray(a, dtype) for a in (points, normals, areas, radiance))
    mask = jnp.asarray(mask, bool)
    maskf = mask.astype(dtype)
    z = points[..., 2]
    mean_area = jnp.sum(areas * maskf) / jnp.maximum(jnp.sum(maskf), 1.0)
    softness = jnp.sqrt(mean_area) if softness is None else jnp.asarray(softness, dtype)
    r2_floor = _R2_FLOOR * mean_area
    pad2 = ((radius, radius), (radius, radius))
    P = jnp.pad(points, pad2 + ((0, 0),))
    N = jnp.pad(normals, pad2 + ((0, 0),))
    A = jnp.pad(areas * maskf, pad2)
    M = jnp.pad(maskf, pad2)
    Z = jnp.pad(jnp.where(mask, z, jnp.inf), pad2, constant_values=jnp.inf)
    L = jnp.pad(radiance * maskf, ((0, 0),) + pad2)
    L = jnp.moveaxis(L, 0, -1)  # (H+2r, W+2r, K)

    def contribution(G, offset):
        du, dv = offset[0], offset[1]
        Xj = _take(P, radius, du, dv, h, w)
        nj = _take(N, radius, du, dv, h, w)
        Aj = _take(A, radius, du, dv, h, w) * _take(M, radius, du, dv, h, w)
        Lj = _take(L, radius, du, dv, h, w)
        diff = Xj - points
        r2 = jnp.sum(diff * diff, -1)
        inv_r = jax.lax.rsqrt(r2 + Aj / jnp.pi + r2_floor)
        cos_i = jnp.maximum(jnp.sum(normals * diff, -1) * inv_r, 0.0)
        cos_j = jnp.maximum(-jnp.sum(nj * diff, -1) * inv_r, 0.0)
        kernel = cos_i * cos_j * Aj / (jnp.pi * r2 + Aj + r2_floor)
        for s in range(1, samples + 1):  # the segment stays in front of the surface it crosses
            t = s / (samples + 1)
            zs = _take(Z, radius, jnp.round(t * du).astype(du.dtype), jnp.round(t * dv).astype(dv.dtype), h, w)
            z_seg = (1 - t) * z + t * Xj[..., 2]
            gap = jnp.minimum(zs - z_seg, 10.0 * softness)  # > 0: the segment passes in front
            kernel = kernel * jax.nn.sigmoid(4.0 * gap / softness + 2.0)
        return G + kernel[..., None] * Lj, None

    G0 = jnp.zeros((h, w, radiance.shape[0]), dtype)
    G, _ = jax.lax.scan(contribution, G0, jnp.asarray(window_offsets(radius), dtype=int))
    alb = jnp.asarray(albedo, dtype)
    alb = alb[..., None] if alb.ndim == 2 else alb
    return jnp.moveaxis(G * alb * maskf[..., None], -1, 0)


def interreflection_from_depth(
    camera, depth, mask, albedo, radiance, radius: int = 8, bounces: int = 1, samples: int = 3, softness=None
):
    """Global light (K, H, W) of a depth map: the geometry of :func:`one_bounce` from ``depth``
    (normals by :func:`sfs_jax.model.geometry.normals_from_depth`), the direct radiance
    ``radiance`` (K, H, W) bounced ``bounces`` times (each bounce lit by the previous one's
    light), summed (docs/model.md, Rendering: interreflection)."""
    if bounces < 1:
        raise InputError(f"interreflection bounces must be ≥ 1, got {bounces}")
    mask = jnp.asarray(mask, bool)
    points = backproject(camera, depth)
    normals = normals_from_depth(camera, depth, mask)
    areas = patch_areas(camera, depth, normals)
    total, light = 0.0, radiance
    for _ in range(bounces):
        light = one_bounce(points, normals, areas, albedo, light, mask, radius, samples, softness)
        total = total + light
    return total
