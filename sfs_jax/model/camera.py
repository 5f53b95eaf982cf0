"""Cameras: pinhole and orthographic projection, Brown–Conrady lens distortion, back-projection.

Conventions (docs/model.md, Conventions): OpenCV camera frame, x right, y down, z forward, centre at the origin;
pixel (u, v) is the centre of column u, row v; depth z is the distance along the optical axis.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float
from skimage.transform import warp

from ._math import safe_normalize

__all__ = [
    "PinholeCamera",
    "OrthographicCamera",
    "Distortion",
    "pixel_grid",
    "backproject",
    "view_directions",
    "distort_points",
    "undistort_points",
    "undistort_image",
]


def _f(x):
    return jnp.asarray(x, dtype=jnp.result_type(float))


def pixel_grid(height: int, width: int, dtype=None):
    """Pixel-centre coordinates (u, v), each (H, W): u the column, v the row."""
    v, u = jnp.meshgrid(jnp.arange(height), jnp.arange(width), indexing="ij")
    dt = jnp.result_type(float) if dtype is None else dtype
    return u.astype(dt), v.astype(dt)


class Distortion(eqx.Module):
    """Brown–Conrady distortion (OpenCV's k1, k2, p1, p2, k3) of normalised image coordinates."""

    k1: Float[Array, ""] = 0.0
    k2: Float[Array, ""] = 0.0
    k3: Float[Array, ""] = 0.0
    p1: Float[Array, ""] = 0.0
    p2: Float[Array, ""] = 0.0

    def apply(self, x, y):
        """Distort normalised coordinates (x, y) = ((u-cx)/fx, (v-cy)/fy) of an ideal pinhole."""
        r2 = x * x + y * y
        radial = 1 + self.k1 * r2 + self.k2 * r2**2 + self.k3 * r2**3
        xd = x * radial + 2 * self.p1 * x * y + self.p2 * (r2 + 2 * x * x)
        yd = y * radial + self.p1 * (r2 + 2 * y * y) + 2 * self.p2 * x * y
        return xd, yd

    def invert(self, xd, yd, iterations: int = 20):
        """Undistort by the fixed-point iteration OpenCV uses (exact for small distortion)."""
        x, y = xd, yd
        for _ in range(iterations):
            r2 = x * x + y * y
            radial = 1 + self.k1 * r2 + self.k2 * r2**2 + self.k3 * r2**3
            dx = 2 * self.p1 * x * y + self.p2 * (r2 + 2 * x * x)
            dy = self.p1 * (r2 + 2 * y * y) + 2 * self.p2 * x * y
            x = (xd - dx) / radial
            y = (yd - dy) / radial
        return x, y

    @property
    def is_identity(self) -> bool:
        """True when every coefficient is a concrete zero; traced coefficients (under jit, grad
        or vmap) count as a distortion, so it is applied and differentiated."""
        coeffs = (self.k1, self.k2, self.k3, self.p1, self.p2)
        if any(isinstance(c, jax.core.Tracer) for c in coeffs):
            return False
        return all(np.all(np.asarray(c) == 0.0) for c in coeffs)


class PinholeCamera(eqx.Module):
    """Perspective camera with intrinsics fx, fy, cx, cy (pixels) and optional distortion.

    Ray through pixel (u, v): d = ((u - cx)/fx, (v - cy)/fy, 1); surface point X = z·d.
    """

    fx: Float[Array, ""]
    fy: Float[Array, ""]
    cx: Float[Array, ""]
    cy: Float[Array, ""]
    distortion: Distortion

    def __init__(self, fx, fy, cx, cy, distortion: Distortion | None = None):
        for name, val in (("fx", fx), ("fy", fy)):
            if not np.all(np.asarray(val) > 0):
                raise ValueError(f"camera.{name} must be > 0 (got {val}); focal lengths are in pixels")
        self.fx, self.fy, self.cx, self.cy = _f(fx), _f(fy), _f(cx), _f(cy)
        self.distortion = Distortion() if distortion is None else distortion

    orthographic = False

    def rays(self, height: int, width: int):
        """Ray directions d(u, v) with d_z = 1, (H, W, 3), distortion removed."""
        u, v = pixel_grid(height, width, self.fx.dtype)
        x, y = (u - self.cx) / self.fx, (v - self.cy) / self.fy
        if not self.distortion.is_identity:
            x, y = self.distortion.invert(x, y)
        return jnp.stack([x, y, jnp.ones_like(x)], axis=-1)

    def project(self, points):
        """Camera-frame points (..., 3) to pixel coordinates (u, v) (distortion applied)."""
        x, y = points[..., 0] / points[..., 2], points[..., 1] / points[..., 2]
        x, y = self.distortion.apply(x, y)
        return self.fx * x + self.cx, self.fy * y + self.cy

    @property
    def K(self):
        return jnp.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])


class OrthographicCamera(eqx.Module):
    """Orthographic camera: X = (s·(u - cx), s·(v - cy), z), view direction (0, 0, -1)
    towards the camera for every pixel; ``scale`` s is the pixel size in scene units."""

    scale: Float[Array, ""]
    cx: Float[Array, ""]
    cy: Float[Array, ""]

    def __init__(self, scale, cx, cy):
        if not np.all(np.asarray(scale) > 0):
            raise ValueError(f"camera.scale must be > 0 (got {scale}); it is the pixel size")
        self.scale, self.cx, self.cy = _f(scale), _f(cx), _f(cy)

    orthographic = True

    def project(self, points):
        return points[..., 0] / self.scale + self.cx, points[..., 1] / self.scale + self.cy


def backproject(camera, depth):
    """Depth map z (H, W) to camera-frame points X (H, W, 3)."""
    h, w = depth.shape[-2:]
    if camera.orthographic:
        u, v = pixel_grid(h, w, depth.dtype)
        return jnp.stack(
            [
                camera.scale * (u - camera.cx) * jnp.ones_like(depth),
                camera.scale * (v - camera.cy) * jnp.ones_like(depth),
                depth,
            ],
            axis=-1,
        )
    return depth[..., None] * camera.rays(h, w).astype(depth.dtype)


def view_directions(camera, points):
    """Unit direction from the surface towards the camera, v = -X/|X| (orthographic: (0,0,-1))."""
    if camera.orthographic:
        return jnp.broadcast_to(jnp.array([0.0, 0.0, -1.0], points.dtype), points.shape)
    return safe_normalize(-points)


def distort_points(camera: PinholeCamera, u, v):
    """Ideal (undistorted) pixel coordinates to the distorted pixels where they are imaged."""
    x, y = (u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy
    xd, yd = camera.distortion.apply(x, y)
    return camera.fx * xd + camera.cx, camera.fy * yd + camera.cy


def undistort_points(camera: PinholeCamera, ud, vd):
    """Distorted pixel coordinates to ideal pinhole pixel coordinates."""
    xd, yd = (ud - camera.cx) / camera.fx, (vd - camera.cy) / camera.fy
    x, y = camera.distortion.invert(xd, yd)
    return camera.fx * x + camera.cx, camera.fy * y + camera.cy


def undistort_image(camera: PinholeCamera, image, order: int = 1):
    """Resample a distorted image (H, W[, C]) onto the ideal pinhole grid (scikit-image warp).

    Output pixel (u, v) takes the value imaged at ``distort_points(u, v)``.
    """
    image = np.asarray(image)
    h, w = image.shape[:2]
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    ud, vd = distort_points(camera, jnp.asarray(u), jnp.asarray(v))
    coords = np.stack([np.asarray(vd), np.asarray(ud)])
    if image.ndim == 2:
        return warp(image, coords, order=order, mode="edge", preserve_range=True).astype(image.dtype)
    chans = [warp(image[..., c], coords, order=order, mode="edge", preserve_range=True) for c in range(image.shape[2])]
    return np.stack(chans, -1).astype(image.dtype)
