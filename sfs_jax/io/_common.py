"""Checks and conversions the loaders share: each failure is a DataError naming the file and the fix."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from ..scene import DataError
from .images import read_image

# Frame used by DiLiGenT and the UW course data: x right, y up, z towards the camera.  The
# OpenCV camera frame (x right, y down, z forward) is that frame rotated by π about x.
Y_UP_TO_OPENCV = np.diag([1.0, -1.0, -1.0])


def y_up_to_opencv(v):
    """Vectors (..., 3) from the (x right, y up, z towards the camera) frame to OpenCV's."""
    return np.asarray(v, np.float64) @ Y_UP_TO_OPENCV.T


def require_file(path, what: str) -> Path:
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{what} {path} not found: check the folder, or give the file")
    return path


def read_npy(path, what: str, fix: str = "save it with numpy.save") -> np.ndarray:
    """A ``.npy`` (or the first array of a ``.npz``) file, or a one-line DataError naming it."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{what} {str(path)!r} not found: give the path of a .npy file")
    try:
        a = np.load(path, allow_pickle=False)
        if hasattr(a, "files"):  # .npz: its first array
            a = a[a.files[0]]
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same error for the user
        first = str(e).splitlines()[0] if str(e) else ""
        raise DataError(f"{what} {path}: not a readable .npy array ({type(e).__name__}: {first}); {fix}") from None
    if not np.issubdtype(a.dtype, np.number) and a.dtype != bool:
        raise DataError(f"{what} {path}: expected an array of numbers, got dtype {a.dtype}; {fix}")
    return a


def read_matrix(path, columns: int, what: str, skiprows: int = 0) -> np.ndarray:
    """A whitespace-separated numeric table (N, columns) from a text file."""
    path = require_file(path, what)
    try:
        a = np.loadtxt(path, ndmin=2, skiprows=skiprows, dtype=np.float64)
    except ValueError as e:
        raise DataError(f"{what} {path} is not a numeric table: {e}; give {columns} numbers per line") from e
    if a.shape[1] != columns:
        raise DataError(f"{what} {path} has {a.shape[1]} columns, expected {columns} per line")
    if not np.isfinite(a).all():
        raise DataError(f"{what} {path} contains NaN or Inf: fix the values")
    return a


def unit_directions(d, source, tol: float = 1e-3) -> np.ndarray:
    """Normalise light directions (K, 3), warning if any was not unit length to within ``tol``."""
    d = np.asarray(d, np.float64)
    if d.ndim != 2 or d.shape[1] != 3:
        raise DataError(f"light directions from {source} must be (K, 3), got {d.shape}")
    if not np.isfinite(d).all():
        raise DataError(f"light directions from {source} contain NaN or Inf: fix the values")
    norm = np.linalg.norm(d, axis=1)
    if np.any(norm < 1e-8):
        bad = np.flatnonzero(norm < 1e-8).tolist()
        raise DataError(
            f"light directions from {source}: rows {bad} are zero vectors; give a direction for every light"
        )
    off = np.abs(norm - 1.0) > tol
    if off.any():
        warnings.warn(
            f"light directions from {source}: {int(off.sum())} are not unit length "
            f"(|d| from {norm.min():.4g} to {norm.max():.4g}); normalised them",
            stacklevel=3,
        )
    return d / norm[:, None]


def stack_images(images: list, paths: list) -> np.ndarray:
    """Stack images (H, W[, C]) into (K, H, W[, C]) after checking they agree in size and are finite."""
    if not images:
        raise DataError("no images to load: the image list is empty (or every image was skipped)")
    ref_shape, ref_path = images[0].shape, paths[0]
    for im, p in zip(images, paths):
        if im.shape != ref_shape:
            raise DataError(
                f"image {p} has shape {im.shape} but {ref_path} has {ref_shape}: "
                "all images must have the same size and channels"
            )
        if not np.isfinite(im).all():
            raise DataError(f"image {p} contains {int((~np.isfinite(im)).sum())} NaN/Inf values: fix or re-export it")
    return np.stack(images).astype(np.float32)


def read_mask(path, shape, threshold: float = 0.5) -> np.ndarray:
    """A mask file as bool (H, W): pixels whose value (any channel) is ≥ ``threshold`` of full range."""
    path = require_file(path, "mask")
    m = read_image(path)
    if m.ndim == 3:
        m = m.max(axis=-1)
    if m.shape != tuple(shape):
        raise DataError(f"mask {path} has size {m.shape}, the images {tuple(shape)}: give a mask of the image size")
    mask = m >= threshold
    if not mask.any():
        raise DataError(f"mask {path} has no pixels ≥ {threshold}: check the file (white = object)")
    return mask
