"""Light calibration from reference spheres: directions from a mirror ball, intensities and the
camera-response exponent from a matte one.  Orthographic views (the sphere is small in the image); the OpenCV camera frame, so
the view direction towards the camera is v = (0, 0, -1).

Mirror sphere (e.g. Seitz's course notes, Woodham 1980): the highlight is where the sphere's
normal n bisects the view and light directions, so the light direction is the view direction
reflected about n,

    l = 2 (n·v) n − v,

not n itself (n is only halfway between v and l).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import binary_erosion
from scipy.optimize import minimize_scalar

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
    "ResponseCalibration",
    "response_exponent_from_reference",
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


def light_intensities_from_reference(
    images, normals, albedo_mask, dirs, min_cos: float = 0.1, saturation: float = 0.99
) -> np.ndarray:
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


# --------------------------------------------------------------------------- camera response


@dataclass(frozen=True)
class ResponseCalibration:
    """The camera-response exponent fitted to a diffuse sphere (:func:`response_exponent_from_reference`).

    gamma:       the exponent g of the config's ``data.gamma``: the files store I^(1/g), so the
                 linear image is I = c^g (c the pixel value in [0, 1])
    intensities: the per-light (K,) or per-light-and-channel (K, C) scales A of the raw-domain
                 model c = A · max(n·l, 0)^(1/g) (the eliminated nuisance parameters)
    rms:         root-mean-square raw-domain residual over the pixels used (last round)
    rms_linear:  the same residual with the exponent fixed at 1 (no response), for comparison
    n_pixels:    pixel values (light × pixel × channel) used in the last round
    circle:      (cx, cy, radius) in pixels of the circle fitted to the mask
    per_channel: for colour images, the exponent fitted to each channel alone (else None)
    gamma_check: the exponent fitted again to the brighter pixels only (n·l > ``check_cos``): a
                 power-law response gives the same value; one that moves (by more than a few
                 per cent, see :attr:`stable`) says the shading is not a power of n·l — e.g. the
                 light model is off near the shadow edge — and the exponent is no camera property
    """

    gamma: float
    intensities: np.ndarray
    rms: float
    rms_linear: float
    n_pixels: int
    circle: tuple
    per_channel: tuple | None = None
    gamma_check: float | None = None
    check_cos: float | None = None

    def stable(self, tolerance: float = 0.03) -> bool:
        """Whether the exponent of the brighter pixels agrees to ``tolerance`` (relative)."""
        return self.gamma_check is None or abs(self.gamma_check / self.gamma - 1.0) <= tolerance


def _erode(mask, pixels: int):
    if pixels <= 0:
        return mask
    return binary_erosion(mask, iterations=int(pixels))


def _fit_power(c, s, group, ngroups, bounds=(0.1, 10.0)):
    """min over β and per-group A of Σ (c - A_group s^β)²; A eliminated in closed form (variable
    projection), β by a bounded scalar search on log β.  Returns β, A (ngroups,), residuals."""
    logs = np.log(s)
    cc = np.bincount(group, c * c, ngroups)

    def parts(beta):
        p = np.exp(beta * logs)
        cp = np.bincount(group, c * p, ngroups)
        pp = np.bincount(group, p * p, ngroups)
        return p, cp, pp

    def cost(t):
        _, cp, pp = parts(np.exp(t))
        return float(np.sum(cc - cp * cp / np.maximum(pp, 1e-300)))

    lo, hi = np.log(bounds[0]), np.log(bounds[1])
    grid = np.linspace(lo, hi, 41)  # coarse scan first: the cost need not be unimodal on the whole range
    t0 = grid[int(np.argmin([cost(t) for t in grid]))]
    step = grid[1] - grid[0]
    t = minimize_scalar(
        cost, bounds=(max(lo, t0 - step), min(hi, t0 + step)), method="bounded", options={"xatol": 1e-10}
    ).x
    beta = float(np.exp(t))
    p, cp, pp = parts(beta)
    A = cp / np.maximum(pp, 1e-300)
    return beta, A, c - A[group] * p


def response_exponent_from_reference(
    images,
    mask,
    dirs,
    *,
    valid=None,
    min_cos: float = 0.2,
    saturation: float | None = 0.99,
    min_value: float = 0.0,
    erode: int = 2,
    rounds: int = 4,
    clip: float = 3.0,
    check_cos: float | None = 0.6,
) -> ResponseCalibration:
    """The camera-response exponent g from images of a matte sphere of known shape.

    images: (K, H, W[, C]) pixel values as the files store them (no response applied; a
            per-image or per-channel scale, e.g. DiLiGenT's division by the light intensities,
            does not matter: it is absorbed in the per-light intensities)
    mask:   (H, W) the sphere; its normals come from the circle fitted to the mask's outline
            (:func:`sphere_normals_from_mask`), orthographic view; never from any ground truth
    dirs:   (K, 3) unit light directions, OpenCV camera frame (directional lights)
    valid:  optional (K, H, W) bool, pixels that may be used (e.g. unsaturated in the raw files)
    saturation: values ≥ this (any channel) are left out (None: no test; give raw values)
    min_cos: only pixels with n·l > ``min_cos`` (lit, away from the shadow edge, where the
            circle's normals and any ambient light matter most)
    erode:  pixels taken off the mask's edge first (rim pixels mix sphere and background)
    rounds, clip: after each fit, values whose residual exceeds ``clip`` robust standard
            deviations (1.4826·MAD) are dropped and the fit repeated (highlights, dust, cast
            shadows); ``rounds`` fits in all
    check_cos: the exponent is fitted again to the pixels with n·l > ``check_cos`` only (same
            outlier rule) as a consistency check (``gamma_check``; None: no check)

    Model: c = A_k · max(n·l_k, 0)^(1/g) with one A per light (and channel): the linearised
    image c^g is then proportional to max(n·l, 0), which is what ``data.gamma: g`` assumes.  The
    A are eliminated in closed form and 1/g found by a scalar search (raw-domain least squares,
    where the noise of the files is).  g > 1: the files brighten the mid-tones (as sRGB does);
    g < 1: the pixel values grow faster than n·l.
    """
    images = np.asarray(images, np.float64)
    if images.ndim not in (3, 4):
        raise DataError(f"images must be (K, H, W) or (K, H, W, C), got shape {images.shape}")
    mask = _check_mask(mask)
    if images.shape[1:3] != mask.shape:
        raise DataError(f"images {images.shape[1:3]} and mask {mask.shape} differ in size")
    dirs = np.asarray(dirs, np.float64)
    k = images.shape[0]
    if dirs.shape != (k, 3):
        raise DataError(f"dirs must be (K, 3) with K = {k} images, got {dirs.shape}")
    dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    circle = fit_circle_to_mask(mask)
    normals = sphere_normals_from_mask(mask)
    use = _erode(mask, erode)
    if use.sum() < 10:
        raise DataError(f"the mask eroded by {erode} pixels keeps {int(use.sum())}: give erode=0 or a larger image")
    if images.ndim == 3:
        images = images[..., None]
    C = images.shape[-1]
    pix = images[:, use]  # (K, N, C)
    s = np.einsum("nd,kd->kn", normals[use], dirs)  # (K, N)
    ok = s > min_cos
    if saturation is not None:
        ok &= np.all(pix < saturation, axis=-1)
    if valid is not None:
        valid = np.asarray(valid, bool)
        if valid.shape != images.shape[:3]:
            raise DataError(f"valid must be (K, H, W) = {images.shape[:3]}, got {valid.shape}")
        ok &= valid[:, use]
    ok = ok[..., None] & np.isfinite(pix) & (pix > min_value)  # (K, N, C)
    kk, nn, ch = np.nonzero(ok)
    if len(kk) < 100:
        raise DataError(
            f"only {len(kk)} sphere pixels are lit (n·l > {min_cos}) and unsaturated: "
            "check the light directions, the mask and the saturation threshold"
        )
    c_all, s_all, g_all = pix[kk, nn, ch], s[kk, nn], kk * C + ch

    def fit(sel):
        beta, A, r = _fit_power(c_all[sel], s_all[sel], g_all[sel], k * C)
        return beta, A, r

    sel = np.ones(len(c_all), bool)
    for _ in range(max(int(rounds), 1)):
        beta, A, r = fit(sel)
        scale = 1.4826 * np.median(np.abs(r - np.median(r)))
        full = c_all - A[g_all] * s_all**beta
        new = np.abs(full) <= clip * max(scale, 1e-12)
        if np.array_equal(new, sel) or new.sum() < 100:
            break
        sel = new
    beta, A, r = fit(sel)
    # the residual with no response (exponent 1), on the same pixels, for comparison
    c1, s1, g1 = c_all[sel], s_all[sel], g_all[sel]
    A1 = np.bincount(g1, c1 * s1, k * C) / np.maximum(np.bincount(g1, s1 * s1, k * C), 1e-300)
    rms_linear = float(np.sqrt(np.mean((c1 - A1[g1] * s1) ** 2)))
    per_channel = None
    if C > 1:
        per_channel = tuple(
            1.0 / _fit_power(c1[ch[sel] == j], s1[ch[sel] == j], g1[ch[sel] == j], k * C)[0] for j in range(C)
        )
    gamma_check = None
    if check_cos is not None and check_cos > min_cos:
        bright = sel & (s_all > check_cos)
        if bright.sum() >= 100:
            gamma_check = 1.0 / _fit_power(c_all[bright], s_all[bright], g_all[bright], k * C)[0]
    A = A.reshape(k, C)
    return ResponseCalibration(
        gamma=1.0 / beta,
        intensities=A[:, 0] if C == 1 else A,
        rms=float(np.sqrt(np.mean(r**2))),
        rms_linear=rms_linear,
        n_pixels=int(sel.sum()),
        circle=circle,
        per_channel=per_channel,
        gamma_check=gamma_check,
        check_cos=check_cos if gamma_check is not None else None,
    )
