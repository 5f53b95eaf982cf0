"""Synthetic geometry: the default camera, its pixel-centre rays, and analytic surfaces.

Every geometry function (:func:`sphere_depth`, :func:`plane_depth`, :func:`gaussian_heightfield`,
:func:`vase_depth`, :func:`ramp_with_step`) intersects the camera's pixel-centre rays with the
surface and returns a :class:`Surface`: depth z (H, W) (0 outside the mask), the mask and the
true normals (H, W, 3), analytic (the gradient of the implicit surface at the hit), in the
OpenCV camera frame and facing the camera.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np

from ..model.camera import PinholeCamera

__all__ = [
    "OBJECT_DEPTH",
    "Surface",
    "default_camera",
    "camera_rays",
    "sphere_depth",
    "plane_depth",
    "random_bumps",
    "gaussian_heightfield",
    "vase_profile",
    "vase_depth",
    "ramp_with_step",
    "GEOMETRIES",
]

OBJECT_DEPTH = 5.0
"""Depth of the centre of every default object (camera units)."""


class Surface(NamedTuple):
    """What a geometry function returns: depth (H, W), 0 outside ``mask``; mask (H, W) bool;
    unit normals (H, W, 3) in the camera frame, facing the camera, 0 outside the mask."""

    depth: np.ndarray
    mask: np.ndarray
    normals: np.ndarray


def default_camera(size: int = 64, width: int | None = None) -> PinholeCamera:
    """Pinhole camera with fx = fy = 2·size (≈ 28° field of view) and the principal point at
    the image centre ((W - 1)/2, (H - 1)/2)."""
    h, w = size, size if width is None else width
    f = 2.0 * size
    return PinholeCamera(f, f, (w - 1) / 2.0, (h - 1) / 2.0)


def camera_rays(camera, height: int, width: int):
    """Pixel-centre rays X = o + t·d with d_z = 1, so the depth of a hit is its parameter t.

    Perspective: o = 0, d = ((u - cx)/fx, (v - cy)/fy, 1) (lens distortion removed);
    orthographic: o = (s(u - cx), s(v - cy), 0), d = (0, 0, 1).  Both (H, W, 3), float64.
    """
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    cx, cy = float(camera.cx), float(camera.cy)
    if camera.orthographic:
        s = float(camera.scale)
        o = np.stack([s * (u - cx), s * (v - cy), np.zeros_like(u)], -1)
        d = np.broadcast_to(np.array([0.0, 0.0, 1.0]), o.shape).copy()
        return o, d
    x, y = (u - cx) / float(camera.fx), (v - cy) / float(camera.fy)
    if not camera.distortion.is_identity:
        x, y = (np.asarray(a, np.float64) for a in camera.distortion.invert(x, y))
    d = np.stack([x, y, np.ones_like(x)], -1)
    return np.zeros_like(d), d


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _face_camera(normals, points, camera):
    """Flip normals so that they face the camera (n·X < 0; orthographic: n_z < 0)."""
    towards = -points if not camera.orthographic else np.broadcast_to([0.0, 0.0, -1.0], points.shape)
    sign = np.where(np.sum(normals * towards, -1, keepdims=True) < 0, -1.0, 1.0)
    return normals * sign


def _surface(t, hit, normals, o, d, camera) -> Surface:
    points = o + t[..., None] * d
    n = _face_camera(_unit(np.where(hit[..., None], normals, [0.0, 0.0, -1.0])), points, camera)
    return Surface(np.where(hit, t, 0.0), hit, np.where(hit[..., None], n, 0.0))


def _first_hit(o, d, inside: Callable, t_near: float, t_far: float, steps: int = 256, bisections: int = 60):
    """First t in [t_near, t_far] where the ray X = o + t·d enters the solid ``inside(X)``:
    a march of ``steps`` samples finds the first inside sample, bisection refines the crossing
    to machine precision.  Returns (t, hit)."""
    ts = np.linspace(t_near, t_far, steps)
    ins = np.stack([inside(o + t * d) for t in ts], -1)  # (H, W, steps)
    hit = ins.any(-1) & ~ins[..., 0]
    k = np.argmax(ins, -1)
    hi = ts[np.maximum(k, 1)]
    lo = ts[np.maximum(k - 1, 0)]
    for _ in range(bisections):
        mid = 0.5 * (lo + hi)
        m = inside(o + mid[..., None] * d)
        hi, lo = np.where(m, mid, hi), np.where(m, lo, mid)
    return hi, hit


# --------------------------------------------------------------------------- geometry


def sphere_depth(camera, height: int, width: int, center=(0.0, 0.0, OBJECT_DEPTH), radius: float = 1.0) -> Surface:
    """Sphere |X - c| = R: the nearer root of |o + t d - c|² = R² (exact), n = (X - c)/R."""
    o, d = camera_rays(camera, height, width)
    c = np.asarray(center, np.float64)
    oc = o - c
    a, b, cc = np.sum(d * d, -1), np.sum(d * oc, -1), np.sum(oc * oc, -1) - radius**2
    disc = b * b - a * cc
    t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
    hit = (disc > 0) & (t > 0)
    return _surface(t, hit, (o + t[..., None] * d - c) / radius, o, d, camera)


def plane_depth(camera, height: int, width: int, point=(0.0, 0.0, OBJECT_DEPTH), normal=(0.3, -0.2, -1.0)) -> Surface:
    """Plane n·(X - p) = 0 filling the image: t = n·(p - o)/(n·d); its normal is n (unit)."""
    o, d = camera_rays(camera, height, width)
    n = _unit(np.asarray(normal, np.float64))
    p = np.asarray(point, np.float64)
    den = np.sum(d * n, -1)
    t = np.sum((p - o) * n, -1) / np.where(den == 0, np.inf, den)
    hit = t > 0
    return _surface(t, hit, np.broadcast_to(n, d.shape), o, d, camera)


def random_bumps(rng: np.random.Generator, num_bumps: int = 8, amplitude: float = 0.25, extent: float = 1.0):
    """Random Gaussian bumps and dents: array (num_bumps, 4) of (x, y, sigma, amplitude)."""
    xy = rng.uniform(-0.7 * extent, 0.7 * extent, (num_bumps, 2))
    sigma = rng.uniform(0.15, 0.35, num_bumps) * extent
    amp = amplitude * rng.uniform(0.5, 1.0, num_bumps) * rng.choice([-1.0, 1.0], num_bumps, p=[0.3, 0.7])
    return np.column_stack([xy, sigma, amp])


def _bumps_height(bumps, x, y):
    """h(x, y) = Σ_k a_k exp(-((x - x_k)² + (y - y_k)²)/(2σ_k²)) and its gradient (h_x, h_y)."""
    h, hx, hy = np.zeros_like(x), np.zeros_like(x), np.zeros_like(x)
    for xk, yk, s, a in bumps:
        g = a * np.exp(-((x - xk) ** 2 + (y - yk) ** 2) / (2 * s * s))
        h += g
        hx -= g * (x - xk) / (s * s)
        hy -= g * (y - yk) / (s * s)
    return h, hx, hy


def gaussian_heightfield(
    camera,
    height: int,
    width: int,
    bumps=None,
    base_depth: float = OBJECT_DEPTH,
    extent: float = 1.0,
    seed: int = 0,
    num_bumps: int = 8,
    amplitude: float = 0.25,
) -> Surface:
    """A square patch |X|, |Y| ≤ extent of the surface Z = z0 - h(X, Y), h a sum of Gaussians
    (positive h comes towards the camera).  ``bumps`` (n, 4) rows (x, y, sigma, amplitude), or
    random ones from ``seed``.  Normal: -(h_x, h_y, 1)/|(h_x, h_y, 1)|, from the analytic gradient."""
    bumps = (
        random_bumps(np.random.default_rng(seed), num_bumps, amplitude, extent)
        if bumps is None
        else np.asarray(bumps, np.float64)
    )
    o, d = camera_rays(camera, height, width)
    reach = float(np.abs(bumps[:, 3]).sum()) + 1e-3

    def inside(X):
        h, _, _ = _bumps_height(bumps, X[..., 0], X[..., 1])
        return X[..., 2] >= base_depth - h

    t, hit = _first_hit(o, d, inside, base_depth - reach, base_depth + reach, steps=96)
    X = o + t[..., None] * d
    hit &= (np.abs(X[..., 0]) <= extent) & (np.abs(X[..., 1]) <= extent)
    _, hx, hy = _bumps_height(bumps, X[..., 0], X[..., 1])
    return _surface(t, hit, -np.stack([hx, hy, np.ones_like(hx)], -1), o, d, camera)


def vase_profile(s):
    """Default vase radius ρ(s) over s ∈ [-1, 1] (top to bottom): a neck above a belly."""
    return 0.5 + 0.18 * np.sin(2.4 * s + 0.9) + 0.05 * np.cos(5.0 * s), 0.18 * 2.4 * np.cos(
        2.4 * s + 0.9
    ) - 0.25 * np.sin(5.0 * s)


def vase_depth(
    camera,
    height: int,
    width: int,
    center=(0.0, 0.0, OBJECT_DEPTH),
    half_height: float = 1.0,
    profile: Callable = vase_profile,
) -> Surface:
    """Surface of revolution about the vertical (image y) axis through ``center``:
    (X - c_x)² + (Z - c_z)² = ρ(s)², s = (Y - c_y)/half_height ∈ [-1, 1] (the top and bottom
    rims are cut open).  ``profile(s)`` returns (ρ, dρ/ds).  Normal: the gradient of the implicit
    function, (X - c_x, -ρ ρ'/half_height, Z - c_z)."""
    c = np.asarray(center, np.float64)
    o, d = camera_rays(camera, height, width)
    rho_max = float(np.max(profile(np.linspace(-1, 1, 513))[0]))

    def radial(X):
        s = (X[..., 1] - c[1]) / half_height
        rho, drho = profile(s)
        return s, rho, drho

    def inside(X):
        s, rho, _ = radial(X)
        return ((X[..., 0] - c[0]) ** 2 + (X[..., 2] - c[2]) ** 2 <= rho**2) & (np.abs(s) <= 1.0)

    t, hit = _first_hit(o, d, inside, c[2] - 1.5 * rho_max, c[2] + 1.5 * rho_max)
    X = o + t[..., None] * d
    s, rho, drho = radial(X)
    on_side = np.abs((X[..., 0] - c[0]) ** 2 + (X[..., 2] - c[2]) ** 2 - rho**2) < 1e-6 * rho_max**2
    hit &= on_side & (np.abs(s) < 1.0)
    grad = np.stack([X[..., 0] - c[0], -rho * drho / half_height, X[..., 2] - c[2]], -1)
    return _surface(t, hit, grad, o, d, camera)


def ramp_with_step(
    camera,
    height: int,
    width: int,
    base_depth: float = OBJECT_DEPTH,
    step: float = 0.4,
    tilt_deg: float = 15.0,
    edge_column: float | None = None,
) -> Surface:
    """Two parallel planes tilted by ``tilt_deg`` about the x axis (Z = z0 + tan(tilt)·Y) with the
    columns u > ``edge_column`` (default: the centre) raised by ``step`` towards the camera.

    The step's wall lies in the plane through the camera centre and the edge column, so it is
    seen edge-on and the depth map jumps there.  The one-pixel seam on the low side of the step
    is left out of the mask, so finite differences never straddle the jump and the normals from
    the depth map stay those of the planes."""
    edge = (width - 1) / 2.0 if edge_column is None else float(edge_column)
    n = np.array([0.0, np.sin(np.radians(tilt_deg)), -np.cos(np.radians(tilt_deg))])
    low = plane_depth(camera, height, width, (0.0, 0.0, base_depth), n)
    high = plane_depth(camera, height, width, (0.0, 0.0, base_depth - step), n)
    u = np.broadcast_to(np.arange(width, dtype=np.float64), (height, width))
    raised = u > edge
    seam = ~raised & (u + 1 > edge)
    depth = np.where(raised, high.depth, low.depth)
    mask = (low.mask & high.mask) & ~seam
    normals = np.where(mask[..., None], low.normals, 0.0)
    return Surface(np.where(mask, depth, 0.0), mask, normals)


GEOMETRIES = {
    "sphere": sphere_depth,
    "plane": plane_depth,
    "heightfield": gaussian_heightfield,
    "vase": vase_depth,
    "ramp": ramp_with_step,
}
