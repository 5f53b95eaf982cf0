"""Synthetic photometric-stereo scenes with exact ground truth, for tests, the demo and benchmarks.

:func:`make_scene` composes small pieces, each usable on its own:

* geometry (:func:`sphere_depth`, :func:`plane_depth`, :func:`gaussian_heightfield`,
  :func:`vase_depth`, :func:`ramp_with_step`): every one intersects the camera's pixel-centre rays
  with the surface and returns a :class:`Surface` — depth z (H, W) (0 outside the mask), the mask
  and the true normals (H, W, 3), analytic (the gradient of the implicit surface at the hit),
  in the OpenCV camera frame and facing the camera;
* albedo maps (:func:`uniform_albedo`, :func:`blob_albedo`, :func:`checker_albedo`);
* light rigs (:func:`ring_rig`): K lights on a ring around the optical axis, aimed at the object;
* cast shadows (:func:`cast_shadows`): screen-space marching of the depth map towards each light;
* sensor noise (:func:`add_noise`): Gaussian or signal-dependent ("shot").

The images are rendered by :func:`sfs_jax.render.render` **from the depth map** (finite-difference
normals; docs/model.md, Depth to normals), not from the analytic normals: a fit of the depth can then reproduce
the noise-free images exactly, and the only gap between the true surface and the best fit is the
finite-difference discretisation.  ``Scene.normals`` holds the analytic normals for the metrics.

Units: the default camera has fx = fy = 2·size (about 28° field of view), its principal point at
the image centre; every object sits around depth 5, lights are 5 units from the object's centre.
Everything is deterministic given ``seed``.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .camera import PinholeCamera
from .lights import DirectionalLight, PointLight, PowerFalloff, stack
from .reflectance import Material
from .render import SceneParams, render
from .scene import Scene, Truth

__all__ = [
    "Surface",
    "OBJECT_DEPTH",
    "default_camera",
    "camera_rays",
    "sphere_depth",
    "plane_depth",
    "gaussian_heightfield",
    "vase_depth",
    "ramp_with_step",
    "uniform_albedo",
    "blob_albedo",
    "checker_albedo",
    "ring_positions",
    "ring_rig",
    "cast_shadows",
    "add_noise",
    "make_scene",
    "GEOMETRIES",
    "ALBEDOS",
    "LIGHT_KINDS",
    "REFLECTANCES",
    "NOISE_KINDS",
]

OBJECT_DEPTH = 5.0
"""Depth of the centre of every default object (camera units)."""


class Surface(NamedTuple):
    """What a geometry function returns: depth (H, W), 0 outside ``mask``; mask (H, W) bool;
    unit normals (H, W, 3) in the camera frame, facing the camera, 0 outside the mask."""

    depth: np.ndarray
    mask: np.ndarray
    normals: np.ndarray


# --------------------------------------------------------------------------- camera and rays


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
    bumps = random_bumps(np.random.default_rng(seed), num_bumps, amplitude, extent) if bumps is None else np.asarray(bumps, np.float64)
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
    return 0.5 + 0.18 * np.sin(2.4 * s + 0.9) + 0.05 * np.cos(5.0 * s), 0.18 * 2.4 * np.cos(2.4 * s + 0.9) - 0.25 * np.sin(5.0 * s)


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


# --------------------------------------------------------------------------- albedo


def _tints(channels: int | None):
    """Per-channel scale of a grey map: None → no channel axis; C → C tints from 1 down to 0.7."""
    return None if channels is None else np.linspace(1.0, 0.7, channels)


def uniform_albedo(height: int, width: int, value: float = 0.7, channels: int | None = None, rng=None):
    """Constant albedo (H, W), or (H, W, C) with channel tints."""
    a = np.full((height, width), float(value))
    t = _tints(channels)
    return a if t is None else a[..., None] * t


def blob_albedo(height: int, width: int, rng=None, num_blobs: int = 10, low: float = 0.3, high: float = 0.9, channels: int | None = None):
    """Smooth random albedo: a sum of random Gaussian blobs on the pixel grid rescaled to
    [low, high]; each channel an independent draw."""
    rng = np.random.default_rng(0) if rng is None else rng
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    size = max(height, width)

    def one():
        a = np.zeros((height, width))
        for _ in range(num_blobs):
            cu, cv = rng.uniform(0, width), rng.uniform(0, height)
            s = rng.uniform(0.08, 0.25) * size
            a += rng.uniform(-1, 1) * np.exp(-((u - cu) ** 2 + (v - cv) ** 2) / (2 * s * s))
        a = (a - a.min()) / max(a.max() - a.min(), 1e-12)
        return low + (high - low) * a

    return one() if channels is None else np.stack([one() for _ in range(channels)], -1)


def checker_albedo(height: int, width: int, squares: int = 8, low: float = 0.3, high: float = 0.8, channels: int | None = None, rng=None):
    """Checkerboard of ``squares`` × ``squares`` cells alternating between ``low`` and ``high``."""
    v, u = np.mgrid[0:height, 0:width]
    cell = ((u * squares) // width + (v * squares) // height) % 2
    a = np.where(cell == 0, float(low), float(high))
    t = _tints(channels)
    return a if t is None else a[..., None] * t


ALBEDOS = {"uniform": uniform_albedo, "blobs": blob_albedo, "checker": checker_albedo}


# --------------------------------------------------------------------------- lights

LIGHT_KINDS = ("point", "spot", "directional", "sphere", "disc")


def ring_positions(num_lights: int, distance: float, polar_deg: float, target=(0.0, 0.0, OBJECT_DEPTH), azimuth0_deg: float = 0.0):
    """Positions (K, 3) on a ring around the optical axis, ``distance`` from ``target`` at polar
    angle a from the axis pointing back to the camera:
        P_k = target + distance · (sin a cos φ_k, -sin a sin φ_k, -cos a),  φ_k = φ0 + 360°·k/K
    (φ = 0: image right, φ = 90°: image up, as in the Mitsuba oracle data)."""
    a = np.radians(polar_deg)
    phi = np.radians(azimuth0_deg + 360.0 * np.arange(num_lights) / num_lights)
    offs = np.stack([np.sin(a) * np.cos(phi), -np.sin(a) * np.sin(phi), -np.cos(a) * np.ones_like(phi)], -1)
    return np.asarray(target, np.float64) + distance * offs


def ring_rig(
    num_lights: int = 8,
    distance: float = 5.0,
    polar_deg: float = 40.0,
    target=(0.0, 0.0, OBJECT_DEPTH),
    kind: str = "point",
    radius: float = 0.0,
    axis=None,
    intensity: float | None = None,
    spot_exponent: float = 4.0,
    azimuth0_deg: float = 0.0,
):
    """K lights of one ``kind`` on a ring (:func:`ring_positions`), stacked into one module.

    kind: ``'point'``; ``'spot'`` (a point light with the LED lobe max(-l·S, 0)^e,
    e = ``spot_exponent``); ``'directional'`` (towards each ring position); ``'sphere'``
    (spherical area light of ``radius``); ``'disc'`` (flat disc of ``radius`` facing S).
    ``axis`` S (3,) or (K, 3): the spot/disc axis, default pointing from each light at ``target``.
    ``intensity`` default: distance² for lights at a position (so E ≈ cos ω at the target), 1 for
    directional lights.
    """
    if kind not in LIGHT_KINDS:
        raise ValueError(f"light kind must be one of {LIGHT_KINDS}, got {kind!r}")
    if num_lights < 1:
        raise ValueError(f"num_lights must be >= 1, got {num_lights}")
    if kind in ("sphere", "disc") and not radius > 0:
        raise ValueError(f"light_radius must be > 0 for {kind!r} lights (got {radius}); use kind='point' for R = 0")
    pos = ring_positions(num_lights, distance, polar_deg, target, azimuth0_deg)
    tgt = np.asarray(target, np.float64)
    axes = _unit(tgt - pos) if axis is None else np.broadcast_to(_unit(np.asarray(axis, np.float64)), pos.shape)
    if kind == "directional":
        inten = 1.0 if intensity is None else intensity
        return stack([DirectionalLight(_unit(p - tgt), inten) for p in pos])
    inten = float(distance) ** 2 if intensity is None else intensity
    if kind == "point":
        lights = [PointLight(p, inten) for p in pos]
    elif kind == "spot":
        lights = [PointLight(p, inten, falloff=PowerFalloff(s, spot_exponent)) for p, s in zip(pos, axes)]
    elif kind == "sphere":
        from .lights import SphereLight  # added to lights.py separately

        lights = [SphereLight(position=p, radius=radius, intensity=inten) for p in pos]
    else:
        from .lights import DiscLight  # added to lights.py separately

        lights = [DiscLight(position=p, axis=s, radius=radius, intensity=inten) for p, s in zip(pos, axes)]
    return stack(lights)


def _light_list(lights):
    from .lights import num_lights

    k = num_lights(lights)
    return [jax.tree.map(lambda x: x[k_] if jnp.ndim(x) > 0 else x, lights) for k_ in range(k)]


# --------------------------------------------------------------------------- cast shadows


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
    for vv, uu, wt in ((v0, u0, (1 - fu) * (1 - fv)), (v0, u1, fu * (1 - fv)), (v1, u0, (1 - fu) * fv), (v1, u1, fu * fv)):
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


# --------------------------------------------------------------------------- noise

NOISE_KINDS = ("gaussian", "shot")


def add_noise(images, sigma: float, kind: str = "gaussian", rng=None):
    """Sensor noise, σ relative to the maximum of the whole stack M:
    ``'gaussian'``: I + σ·M·N(0, 1);  ``'shot'`` (Poisson-like, signal dependent):
    I + σ·sqrt(M·I)·N(0, 1), whose standard deviation is σ·M at the brightest pixel.
    Values are not clipped (the noise stays zero-mean)."""
    if kind not in NOISE_KINDS:
        raise ValueError(f"noise_kind must be one of {NOISE_KINDS}, got {kind!r}")
    if sigma < 0:
        raise ValueError(f"noise must be >= 0 (a fraction of the image maximum), got {sigma}")
    images = np.asarray(images, np.float64)
    if sigma == 0:
        return images
    rng = np.random.default_rng(0) if rng is None else rng
    m = float(images.max())
    std = sigma * m if kind == "gaussian" else sigma * np.sqrt(m * np.maximum(images, 0.0))
    return images + std * rng.standard_normal(images.shape)


# --------------------------------------------------------------------------- the scene

REFLECTANCES = {"lambert": "none", "blinn_phong": "blinn_phong", "phong": "phong"}


def make_scene(
    scene: str = "sphere",
    size: int = 64,
    num_lights: int = 8,
    light: str = "point",
    light_radius: float = 0.0,
    light_distance: float = 5.0,
    light_polar_deg: float = 40.0,
    reflectance: str = "lambert",
    specular: float = 0.5,
    shininess: float = 30.0,
    ambient: float = 0.0,
    albedo: str = "uniform",
    noise: float = 0.0,
    noise_kind: str = "gaussian",
    shadows: bool = False,
    seed: int = 0,
    camera=None,
    dtype=np.float32,
    channels: int | None = None,
) -> Scene:
    """A synthetic scene: geometry ``scene`` (:data:`GEOMETRIES`) seen by ``camera`` (default
    :func:`default_camera`) at ``size`` × ``size``, lit by a :func:`ring_rig` of ``num_lights``
    lights of kind ``light`` aimed at the object centre, with ``reflectance`` ``'lambert'``,
    ``'blinn_phong'`` or ``'phong'`` (global ``specular`` strength and ``shininess``; an
    ``ambient`` offset b added to every pixel of the object, shadowed or not), an
    ``albedo`` map (:data:`ALBEDOS`; ``channels`` C gives colour), optional cast ``shadows``
    (:func:`cast_shadows`, stored in ``Scene.visibility``) and ``noise`` (:func:`add_noise`).

    Images are rendered from the depth map (see the module docstring); ``Scene.normals`` are the
    analytic normals.  The rendering runs in JAX's default precision (enable x64 for float64);
    ``dtype`` is the dtype of the returned arrays.
    """
    if scene not in GEOMETRIES:
        raise ValueError(f"scene must be one of {tuple(GEOMETRIES)}, got {scene!r}")
    if albedo not in ALBEDOS:
        raise ValueError(f"albedo must be one of {tuple(ALBEDOS)}, got {albedo!r}")
    if reflectance not in REFLECTANCES:
        raise ValueError(f"reflectance must be one of {tuple(REFLECTANCES)}, got {reflectance!r}")
    if noise_kind not in NOISE_KINDS:
        raise ValueError(f"noise_kind must be one of {NOISE_KINDS}, got {noise_kind!r}")
    if size < 4:
        raise ValueError(f"size must be >= 4 pixels, got {size}")
    if channels is not None and channels < 1:
        raise ValueError(f"channels must be None (grey) or >= 1, got {channels}")
    seeds = np.random.SeedSequence(seed).spawn(3)
    camera = default_camera(size) if camera is None else camera
    h = w = size

    geo = {"seed": int(seeds[0].generate_state(1)[0])} if scene == "heightfield" else {}
    surf = GEOMETRIES[scene](camera, h, w, **geo)
    if not surf.mask.any():
        raise ValueError(f"the {scene!r} object is not in view of the camera; use the default camera or move it")
    a_map = ALBEDOS[albedo](h, w, channels=channels, rng=np.random.default_rng(seeds[1]))
    lobe = REFLECTANCES[reflectance]
    material = Material(a_map, specular if lobe != "none" else 0.0, shininess, ambient=ambient, lobe=lobe)
    target = (0.0, 0.0, OBJECT_DEPTH)
    lights = ring_rig(num_lights, light_distance, light_polar_deg, target, kind=light, radius=light_radius)
    visibility = cast_shadows(camera, surf.depth, surf.mask, lights) if shadows else None

    params = SceneParams(jnp.asarray(surf.depth), material, lights, jnp.ones(num_lights))
    clean = np.asarray(render(params, camera, jnp.asarray(surf.mask), None if visibility is None else jnp.asarray(visibility)))
    images = add_noise(clean, noise, noise_kind, np.random.default_rng(seeds[2]))

    meta = {
        "generator": "synthetic",
        "scene": scene,
        "light": light,
        "reflectance": reflectance,
        "light_radius": float(light_radius),
        "light_distance": float(light_distance),
        "light_polar_deg": float(light_polar_deg),
        "num_lights": int(num_lights),
        "albedo": albedo,
        "specular": float(specular) if lobe != "none" else 0.0,
        "shininess": float(shininess),
        "ambient": float(ambient),
        "noise": float(noise),
        "noise_kind": noise_kind,
        "shadows": bool(shadows),
        "seed": int(seed),
        "size": int(size),
        "channels": channels,
        "normals_used_for_images": "finite differences of the depth map",
    }
    cast = lambda x: None if x is None else np.asarray(x, dtype)  # noqa: E731
    out = Scene(
        images=cast(images),
        mask=np.asarray(surf.mask, bool),
        camera=camera,
        lights=lights,
        valid=None,
        truth=Truth(depth=cast(surf.depth), normals=cast(surf.normals), albedo=cast(a_map),
                    specular=None if lobe == "none" else np.full((h, w), specular, dtype),
                    visibility=cast(visibility), material=material),
        name=f"synthetic_{scene}",
        meta=meta,
    )
    return out.validate()
