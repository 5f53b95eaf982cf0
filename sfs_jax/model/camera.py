"""Cameras: pinhole and orthographic projection, OpenCV lens distortion (Brown–Conrady and the
rational model), back-projection.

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

from ..errors import InputError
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
    """OpenCV's lens distortion of normalised image coordinates: Brown–Conrady (k1, k2, p1, p2,
    k3) and the rational model's denominator (k4, k5, k6); all zero is the ideal pinhole.

        r² = x² + y²,   R = (1 + k1 r² + k2 r⁴ + k3 r⁶) / (1 + k4 r² + k5 r⁴ + k6 r⁶)
        x_d = x R + 2 p1 x y + p2 (r² + 2 x²),   y_d = y R + p1 (r² + 2 y²) + 2 p2 x y
    """

    k1: Float[Array, ""] = 0.0
    k2: Float[Array, ""] = 0.0
    k3: Float[Array, ""] = 0.0
    p1: Float[Array, ""] = 0.0
    p2: Float[Array, ""] = 0.0
    k4: Float[Array, ""] = 0.0
    k5: Float[Array, ""] = 0.0
    k6: Float[Array, ""] = 0.0

    def radial(self, r2):
        """R(r²) = (1 + k1 r² + k2 r⁴ + k3 r⁶) / (1 + k4 r² + k5 r⁴ + k6 r⁶) and dR/d(r²)."""
        num = 1 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
        den = 1 + r2 * (self.k4 + r2 * (self.k5 + r2 * self.k6))
        d_num = self.k1 + r2 * (2 * self.k2 + 3 * r2 * self.k3)
        d_den = self.k4 + r2 * (2 * self.k5 + 3 * r2 * self.k6)
        return num / den, (d_num * den - num * d_den) / (den * den)

    def tangential(self, x, y, r2):
        """The decentring terms (2 p1 x y + p2 (r² + 2x²), p1 (r² + 2y²) + 2 p2 x y)."""
        return 2 * self.p1 * x * y + self.p2 * (r2 + 2 * x * x), self.p1 * (r2 + 2 * y * y) + 2 * self.p2 * x * y

    def apply(self, x, y):
        """Distort normalised coordinates (x, y) = ((u-cx)/fx, (v-cy)/fy) of an ideal pinhole."""
        r2 = x * x + y * y
        radial, _ = self.radial(r2)
        dx, dy = self.tangential(x, y, r2)
        return x * radial + dx, y * radial + dy

    def jacobian(self, x, y):
        """∂(x_d, y_d)/∂(x, y) as (a, b, d) of the symmetric matrix [[a, b], [b, d]]:
        a = R + 2x² R' + 2 p1 y + 6 p2 x,  b = 2xy R' + 2 p1 x + 2 p2 y,  d = R + 2y² R' + 6 p1 y + 2 p2 x."""
        r2 = x * x + y * y
        radial, slope = self.radial(r2)
        a = radial + 2 * x * x * slope + 2 * self.p1 * y + 6 * self.p2 * x
        b = 2 * x * y * slope + 2 * self.p1 * x + 2 * self.p2 * y
        d = radial + 2 * y * y * slope + 6 * self.p1 * y + 2 * self.p2 * x
        return a, b, d

    def invert(self, xd, yd, iterations: int = 8, newton: int = 3):
        """Undistort: OpenCV's fixed-point iteration x ← (x_d − Δx(x)) / R(r²) from x = x_d, then
        Newton steps on apply(x) = x_d (the 2×2 :meth:`jacobian`), which converge where the
        fixed point is slow (strong or rational lenses)."""
        x, y = xd, yd
        for _ in range(iterations):
            r2 = x * x + y * y
            radial, _ = self.radial(r2)
            dx, dy = self.tangential(x, y, r2)
            x, y = (xd - dx) / radial, (yd - dy) / radial
        for _ in range(newton):
            ex, ey = self.apply(x, y)
            ex, ey = ex - xd, ey - yd
            a, b, d = self.jacobian(x, y)
            det = a * d - b * b
            x, y = x - (d * ex - b * ey) / det, y - (a * ey - b * ex) / det
        return x, y

    @property
    def coefficients(self) -> tuple:
        """(k1, k2, p1, p2, k3, k4, k5, k6): OpenCV's order."""
        return (self.k1, self.k2, self.p1, self.p2, self.k3, self.k4, self.k5, self.k6)

    @property
    def is_identity(self) -> bool:
        """True when every coefficient is a concrete zero; traced coefficients (under jit, grad
        or vmap) count as a distortion, so it is applied and differentiated."""
        coeffs = self.coefficients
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
                raise InputError(f"camera.{name} must be > 0 (got {val}); focal lengths are in pixels")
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
            raise InputError(f"camera.scale must be > 0 (got {scale}); it is the pixel size")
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
