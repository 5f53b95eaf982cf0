"""Light calibration from reference spheres: directions from a mirror ball, intensities from a
matte one.  Orthographic views (the sphere is small in the image); the OpenCV camera frame, so
the view direction towards the camera is v = (0, 0, -1).

Mirror sphere (e.g. Seitz's course notes, Woodham 1980): the highlight is where the sphere's
normal n bisects the view and light directions, so the light direction is the view direction
reflected about n,

    l = 2 (n·v) n − v,

not n itself (n is only halfway between v and l).
"""

from __future__ import annotations

import numpy as np

from .scene import DataError

__all__ = [
    "mask_boundary_points",
    "fit_circle",
    "fit_circle_to_mask",
    "sphere_normals",
    "sphere_normals_from_mask",
    "highlight_centroids",
    "reflect_view",
    "light_directions_from_chrome_sphere",
    "light_intensities_from_reference",
]

VIEW = np.array([0.0, 0.0, -1.0])  # towards the camera, OpenCV frame, orthographic


def _check_mask(mask, what="mask") -> np.ndarray:
    mask = np.asarray(mask, bool)
    if mask.ndim != 2:
        raise DataError(f"{what} must be (H, W), got shape {mask.shape}")
    if mask.sum() < 10:
        raise DataError(f"{what} has {int(mask.sum())} pixels: too few to fit a sphere; check the mask")
    return mask


def mask_boundary_points(mask) -> np.ndarray:
    """Sub-pixel edge points (u, v) of a mask: midpoints between each object pixel and its
    4-neighbours outside the object (the edge lies between pixel centres), (N, 2)."""
    m = np.asarray(mask, bool)
    pts = []
    v, u = np.nonzero(m[:, :-1] != m[:, 1:])
    pts.append(np.stack([u + 0.5, v], -1))
    v, u = np.nonzero(m[:-1, :] != m[1:, :])
    pts.append(np.stack([u, v + 0.5], -1))
    return np.concatenate(pts).astype(np.float64)


def fit_circle(points) -> tuple[float, float, float]:
    """Algebraic least-squares circle (Kåsa): u² + v² = 2a·u + 2b·v + c, radius² = c + a² + b².
    Returns (cx, cy, radius)."""
    p = np.asarray(points, np.float64)
    A = np.column_stack([2 * p[:, 0], 2 * p[:, 1], np.ones(len(p))])
    a, b, c = np.linalg.lstsq(A, (p**2).sum(1), rcond=None)[0]
    return float(a), float(b), float(np.sqrt(c + a * a + b * b))


def fit_circle_to_mask(mask) -> tuple[float, float, float]:
    """Centre (cx, cy) and radius in pixels of the circle fitted to a sphere mask's outline."""
    return fit_circle(mask_boundary_points(_check_mask(mask)))


def sphere_normals(u, v, cx, cy, radius) -> np.ndarray:
    """Normals of an orthographically viewed sphere at pixels (u, v), facing the camera (OpenCV):
    n = ((u - cx)/R, (v - cy)/R, -sqrt(1 - x² - y²)); pixels past the rim get the rim normal."""
    x, y = (np.asarray(u, np.float64) - cx) / radius, (np.asarray(v, np.float64) - cy) / radius
    rho = np.hypot(x, y)
    scale = np.where(rho > 1.0, 1.0 / np.maximum(rho, 1e-12), 1.0)
    x, y = x * scale, y * scale
    return np.stack([x, y, -np.sqrt(np.clip(1.0 - x * x - y * y, 0.0, None))], -1)


def sphere_normals_from_mask(mask) -> np.ndarray:
    """Ground-truth normals (H, W, 3) of a sphere from the circle fitted to its mask, zero outside."""
    mask = _check_mask(mask)
    cx, cy, r = fit_circle_to_mask(mask)
    v, u = np.mgrid[: mask.shape[0], : mask.shape[1]]
    return np.where(mask[..., None], sphere_normals(u, v, cx, cy, r), 0.0)


def highlight_centroids(images, mask, fraction: float = 0.9) -> np.ndarray:
    """Per image, the centroid (u, v) of the mask pixels at least ``fraction`` of that image's
    brightest masked value (the mirror ball's highlight), (K, 2)."""
    images = np.asarray(images, np.float64)
    if images.ndim == 4:
        images = images.mean(-1)
    mask = _check_mask(mask)
    if images.shape[1:] != mask.shape:
        raise DataError(f"images {images.shape[1:]} and mask {mask.shape} differ in size")
    v, u = np.mgrid[: mask.shape[0], : mask.shape[1]]
    out = []
    for k, im in enumerate(images):
        vals = np.where(mask, im, -np.inf)
        top = vals.max()
        if not np.isfinite(top) or top <= 0:
            raise DataError(f"image {k} has no highlight inside the sphere mask (all dark): check the image")
        sel = vals >= fraction * top
        w = im[sel]
        out.append([np.average(u[sel], weights=w), np.average(v[sel], weights=w)])
    return np.asarray(out)


def reflect_view(normals, view=VIEW) -> np.ndarray:
    """Mirror reflection of the view direction about the normal: l = 2(n·v)n − v."""
    n = np.asarray(normals, np.float64)
    v = np.asarray(view, np.float64)
    return 2.0 * (n @ v)[..., None] * n - v


def light_directions_from_chrome_sphere(images, mask, fraction: float = 0.9) -> np.ndarray:
    """Unit light directions (K, 3), OpenCV frame, from images (K, H, W[, C]) of a mirror sphere
    and its mask: fit the sphere's outline, find each highlight, reflect the view about the
    sphere normal there."""
    cx, cy, r = fit_circle_to_mask(mask)
    uv = highlight_centroids(images, mask, fraction)
    n = sphere_normals(uv[:, 0], uv[:, 1], cx, cy, r)
    l = reflect_view(n)
    return l / np.linalg.norm(l, axis=-1, keepdims=True)


def light_intensities_from_reference(images, normals, albedo_mask, dirs, min_cos: float = 0.1, saturation: float = 0.99) -> np.ndarray:
    """Relative light intensities from a diffuse reference of uniform albedo (a matte sphere).

    Lambert's law, I_k = E_k · max(n·l_k, 0) with the albedo folded into E_k, fitted by least
    squares per light over the reference pixels that face the light (n·l_k > ``min_cos``, away
    from the shadow edge) and are below ``saturation``: E_k = Σ I s / Σ s², s = n·l_k.
    Returns (K,) for grey images, (K, C) for colour.
    """
    images = np.asarray(images, np.float64)
    n = np.asarray(normals, np.float64)[np.asarray(albedo_mask, bool)]
    dirs = np.asarray(dirs, np.float64)
    if dirs.shape != (images.shape[0], 3):
        raise DataError(f"dirs must be (K, 3) with K = {images.shape[0]} images, got {dirs.shape}")
    if n.shape[0] == 0:
        raise DataError("albedo_mask selects no pixels: give the reference object's mask")
    pix = images[:, np.asarray(albedo_mask, bool)]  # (K, N[, C])
    out = []
    for k in range(len(dirs)):
        s = n @ dirs[k]
        I = pix[k]
        ok = (s > min_cos) & (np.all(I < saturation, axis=-1) if I.ndim == 2 else I < saturation)
        if ok.sum() < 10:
            raise DataError(f"light {k}: fewer than 10 reference pixels face it unsaturated; check dirs and images")
        sk = s[ok] if I.ndim == 1 else s[ok][:, None]
        out.append((I[ok] * sk).sum(0) / (sk**2).sum(0))
    return np.asarray(out)
