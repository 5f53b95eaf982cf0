"""Preparing captures for the fit: masks, resolution, lens distortion, direct/global separation.

All functions take and return NumPy arrays or :class:`~sfs_jax.scene.Scene` objects; none
modifies its input.
"""

from __future__ import annotations

import dataclasses
import inspect

import numpy as np
from scipy import ndimage
from skimage import filters, measure, morphology

from .errors import InputError
from .model.camera import Distortion, OrthographicCamera, PinholeCamera, undistort_image
from .scene import DataError, Scene

__all__ = [
    "auto_mask",
    "downsample",
    "downsample_cuts",
    "downsample_known_depth",
    "block_all",
    "block_mean",
    "undistort_scene",
    "separate_direct_global",
]


def auto_mask(
    images, threshold=None, min_size: int = 64, closing: int = 2, fill_holes: bool = True, largest: bool = True
) -> np.ndarray:
    """Object mask (H, W) from a stack (K, H, W), (K, H, W, C) or one image (H, W): threshold the per-pixel maximum
    over images (and channels) — at ``threshold``, or Otsu's if None — then a morphological
    closing with a disc of radius ``closing``, small objects (< ``min_size`` pixels) removed,
    holes filled, and (``largest``) only the largest connected component kept."""
    a = np.asarray(images, np.float64)
    if a.ndim not in (2, 3, 4):
        raise InputError(f"auto_mask: images must be (H, W), (K, H, W) or (K, H, W, C), got shape {a.shape}")
    bright = {2: lambda: a, 3: lambda: a.max(axis=0), 4: lambda: a.max(axis=(0, 3))}[a.ndim]()
    if not np.isfinite(bright).all():
        raise DataError("auto_mask: images contain NaN/Inf; fix them before masking")
    t = filters.threshold_otsu(bright) if threshold is None else float(threshold)
    mask = bright > t
    if closing > 0:
        mask = morphology.closing(mask, morphology.disk(closing)).astype(bool)
    if min_size > 0:
        mask = (
            morphology.remove_small_objects(mask, max_size=min_size - 1)
            if _has_max_size()
            else morphology.remove_small_objects(mask, min_size=min_size)
        )
    if fill_holes:
        mask = ndimage.binary_fill_holes(mask)
    if largest and mask.any():
        lab = measure.label(mask)
        mask = lab == np.argmax(np.bincount(lab.ravel())[1:]) + 1
    if not mask.any():
        raise DataError(f"auto_mask: no pixel above the threshold {t:.4g}; give a lower threshold")
    return mask


def _has_max_size() -> bool:
    return "max_size" in inspect.signature(morphology.remove_small_objects).parameters


# --------------------------------------------------------------------------- resolution


def block_mean(a, factor: int, axes=(0, 1)):
    """Mean over non-overlapping factor×factor blocks of the two ``axes`` (cropped to multiples)."""
    a = np.asarray(a)
    i, j = axes
    h, w = (a.shape[i] // factor) * factor, (a.shape[j] // factor) * factor
    a = np.take(np.take(a, np.arange(h), axis=i), np.arange(w), axis=j)
    shape = list(a.shape)
    shape[j : j + 1] = [w // factor, factor]
    shape[i : i + 1] = [h // factor, factor]
    return a.reshape(shape).mean(axis=(i + 1, j + 2))


def block_all(a, factor: int, axes=(0, 1)):
    """Whether every element of each factor×factor block of the two ``axes`` is true."""
    return block_mean(np.asarray(a, np.float64), factor, axes) >= 1.0 - 1e-9


def _downsampled_camera(camera, factor: int):
    """Intrinsics for block-averaged pixels: new pixel centre u' ↔ old u = f·u' + (f − 1)/2."""
    shift = (factor - 1) / 2.0
    if camera.orthographic:
        return OrthographicCamera(camera.scale * factor, (camera.cx - shift) / factor, (camera.cy - shift) / factor)
    return PinholeCamera(
        camera.fx / factor,
        camera.fy / factor,
        (camera.cx - shift) / factor,
        (camera.cy - shift) / factor,
        camera.distortion,
    )


def downsample_known_depth(known_depth, known_weight, factor: int):
    """Sparse known depths (NaN where unknown) and their weights (None: 1) at 1/``factor``
    resolution: each block's depth is the weighted mean of its known entries (NaN where it has
    none), its weight the block mean of the weights with unknown pixels counted 0 — the sum
    over the block / factor², so the prior keeps its balance with the data term, whose pixel
    count also falls factor²-fold.  Returns (depth, weight), float32."""
    d = np.asarray(known_depth, np.float64)
    known = np.isfinite(d)
    w = np.ones(d.shape) if known_weight is None else np.asarray(known_weight, np.float64)
    w = np.where(known, w, 0.0)
    dz = np.where(known, d, 0.0)
    ws, wd = block_mean(w, factor), block_mean(w * dz, factor)
    cnt, plain = block_mean(known.astype(np.float64), factor), block_mean(dz, factor)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(
            ws > 0, wd / np.where(ws > 0, ws, 1.0), np.where(cnt > 0, plain / np.where(cnt > 0, cnt, 1.0), np.nan)
        )
    return out.astype(np.float32), ws.astype(np.float32)


def downsample_cuts(cuts, factor: int) -> np.ndarray:
    """(2, H/f, W/f) cuts of a block-averaged grid: the pair of blocks (B, B + e) is cut where a
    pair of pixels crossing from B into B + e is — the pixels of B's last column (along u) or
    last row (along v)."""
    c = np.asarray(cuts, bool)
    h, w = c.shape[1] // factor, c.shape[2] // factor
    cu = c[0, : h * factor, factor - 1 : w * factor : factor].reshape(h, factor, w).any(1)
    cv = c[1, factor - 1 : h * factor : factor, : w * factor].reshape(h, w, factor).any(2)
    return np.stack([cu, cv])


def downsample(scene: Scene, factor: int) -> Scene:
    """A scene at 1/``factor`` resolution: images, depth, albedo and visibility block-averaged,
    normals averaged and renormalised, mask and valid kept where the whole block is, intrinsics
    scaled so every 3D point still projects to the same (scaled) place; known depths of a
    partial-depth prior averaged over each block's known entries
    (:func:`downsample_known_depth`)."""
    if int(factor) != factor or factor < 1:
        raise InputError(f"downsample: factor must be a positive integer, got {factor}")
    factor = int(factor)
    if factor == 1:
        return scene
    mask = block_all(scene.mask, factor)
    if not mask.any():
        raise DataError(
            f"downsample: no block of {factor}×{factor} pixels lies wholly in the mask; use a smaller factor"
        )

    def normals(n):
        n = block_mean(n, factor)
        return np.where(mask[..., None], n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12), 0.0).astype(
            np.float32
        )

    truth = None
    if scene.truth is not None:
        truth = scene.truth.map(
            lambda a: block_mean(a, factor).astype(np.float32),
            lambda v: block_mean(v, factor, (1, 2)).astype(np.float32),
            normals,
        )
    known_depth, known_weight = None, None
    if scene.known_depth is not None:
        known_depth, known_weight = downsample_known_depth(scene.known_depth, scene.known_weight, factor)
    return dataclasses.replace(
        scene,
        images=block_mean(scene.images, factor, (1, 2)).astype(np.float32),
        mask=mask,
        camera=_downsampled_camera(scene.camera, factor),
        valid=None if scene.valid is None else block_all(scene.valid, factor, (1, 2)),
        truth=truth,
        known_depth=known_depth,
        known_weight=known_weight,
        cuts=None if scene.cuts is None else downsample_cuts(scene.cuts, factor),
        meta={**scene.meta, "downsample": scene.meta.get("downsample", 1) * factor},
    ).validate()


# --------------------------------------------------------------------------- lens distortion


def undistort_scene(scene: Scene) -> Scene:
    """Resample every image and map onto the ideal pinhole grid (:func:`sfs_jax.model.camera.undistort_image`,
    all of OpenCV's k1 k2 p1 p2 k3 k4 k5 k6); the returned camera has no distortion.  Masks and
    validity use nearest-neighbour sampling."""
    cam = scene.camera
    if cam.orthographic or cam.distortion.is_identity:
        return scene

    def lin(a):
        return None if a is None else undistort_image(cam, a, order=1)

    def nearest(a):
        return None if a is None else undistort_image(cam, np.asarray(a, np.float32), order=0) > 0.5

    images = np.stack([undistort_image(cam, im, order=1) for im in scene.images])
    valid = None if scene.valid is None else np.stack([nearest(v) for v in scene.valid])
    mask = nearest(scene.mask)
    known_depth, known_weight = None, None
    if scene.known_depth is not None:
        # sparse samples: nearest neighbour, so no known depth is blended with an unknown one
        kd = np.asarray(scene.known_depth, np.float32)
        known = nearest(np.isfinite(kd))
        known_depth = np.where(known, undistort_image(cam, np.nan_to_num(kd, nan=0.0), order=0), np.nan)
        if scene.known_weight is not None:
            known_weight = undistort_image(cam, np.asarray(scene.known_weight, np.float32), order=0)

    def normals(n):
        n = lin(n)
        return np.where(mask[..., None], n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12), 0.0)

    truth = None if scene.truth is None else scene.truth.map(lin, normals_fn=normals)
    return dataclasses.replace(
        scene,
        images=images.astype(np.float32),
        mask=mask,
        camera=PinholeCamera(cam.fx, cam.fy, cam.cx, cam.cy, Distortion()),
        valid=valid,
        truth=truth,
        known_depth=known_depth,
        known_weight=known_weight,
        meta={**scene.meta, "undistorted": True},
    ).validate()


# --------------------------------------------------------------------------- direct / global


def separate_direct_global(images_under_shifted_patterns, lit_fraction: float = 0.5):
    """Direct and global radiance from images under shifted high-frequency patterns
    (Nayar, Krishnan, Grossberg & Raskar, SIGGRAPH 2006).

    With a fraction α of the source's pixels lit, a scene point sees, over the shifts,
    L_max = L_d + α L_g (when it is lit) and L_min = α L_g (when it is not), so

        L_d = L_max − L_min,   L_g = L_min / α        (α = ½: L_g = 2 L_min).

    images_under_shifted_patterns: (N, H, W[, C]), N ≥ 2 shifts covering every point lit and unlit.
    Returns (L_d, L_g), each (H, W[, C]).
    """
    a = np.asarray(images_under_shifted_patterns, np.float64)
    if a.ndim < 3 or a.shape[0] < 2:
        raise InputError("separate_direct_global: give a stack (N, H, W[, C]) of N >= 2 pattern images")
    if not 0.0 < lit_fraction < 1.0:
        raise InputError(f"separate_direct_global: lit_fraction must be in (0, 1), got {lit_fraction}")
    l_max, l_min = a.max(axis=0), a.min(axis=0)
    return l_max - l_min, l_min / lit_fraction
