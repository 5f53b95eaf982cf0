"""Reading images as floats: integers scaled to [0, 1] by their bit depth, linear floats kept.

The decoders are in :mod:`sfs_jax.io.formats` (imagecodecs for PNG and Radiance HDR, tifffile for
TIFF, the optional OpenEXR and rawpy for EXR and camera RAW).  A 16-bit PNG (DiLiGenT's format)
keeps every bit: readers built on Pillow (imageio's default, ``skimage.io``) return 16-bit RGB as
8 bit, since Pillow has no 16-bit RGB mode.

Integer pixels (8/16-bit PNG and TIFF, JPEG, TGA, RAW) are divided by their type's full range.
Float pixels (Radiance HDR, OpenEXR, float TIFF) are linear radiance already: they are kept as
they are, not divided by a bit depth, and may exceed 1.

Camera response: :func:`linearize` undoes a gamma curve, the sRGB curve or a tabulated response.
It does not know where the pixels came from: a ``data.gamma`` given for float files raises
their linear values to that power too, so leave it unset for HDR, EXR and float TIFF.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..scene import DataError
from .formats import decode

__all__ = [
    "read_image",
    "to_unit_float",
    "linearize",
    "srgb_to_linear",
    "read_response_table",
    "apply_response",
    "raw_valid",
]


def _require_file(path) -> Path:
    path = Path(path)
    if not path.is_file():
        raise DataError(f"image file {path} not found: check the path (and the list of file names that names it)")
    return path


def to_unit_float(a: np.ndarray, path="image") -> np.ndarray:
    """Integer images to [0, 1] by their type's full range; float images kept as they are."""
    if a.dtype == np.bool_:
        return a.astype(np.float32)
    if np.issubdtype(a.dtype, np.integer):
        return (a.astype(np.float64) / np.iinfo(a.dtype).max).astype(np.float32)
    if np.issubdtype(a.dtype, np.floating):
        return a.astype(np.float32)
    raise DataError(f"{path}: unsupported pixel type {a.dtype}; save it as 8/16-bit integer or float")


def read_image(path, expect_16bit: bool | None = None, as_float: bool = True) -> np.ndarray:
    """Read an image file as float32: integers scaled to [0, 1] by their full range, floats kept.

    Formats: see :mod:`sfs_jax.io.formats` (PNG, TIFF, Radiance HDR, OpenEXR, RAW/DNG, JPEG, TGA).
    ``expect_16bit=True`` warns when the file holds only 8 bits (the data set promised 16, so the
    file was probably re-saved by an 8-bit tool).  Alpha channels are dropped.
    ``as_float=False`` returns the decoded array (integer or float) instead.
    """
    path = _require_file(path)
    a = decode(path)
    if expect_16bit and a.dtype == np.uint8:
        warnings.warn(
            f"{path} is an 8-bit {path.suffix.lstrip('.').upper()} where 16 bits were expected: "
            "precision is lost; use the original 16-bit files",
            stacklevel=2,
        )
    if a.ndim == 3 and a.shape[-1] in (2, 4):
        a = a[..., :-1]  # drop alpha
    if a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    return to_unit_float(a, path) if as_float else a


# --------------------------------------------------------------------------- camera response


def srgb_to_linear(c):
    """The sRGB decoding curve (IEC 61966-2-1): c/12.92 for c ≤ 0.04045, else ((c+0.055)/1.055)^2.4."""
    c = np.asarray(c, np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((np.maximum(c, 0.04045) + 0.055) / 1.055) ** 2.4)


def linearize(image, gamma=None, response=None) -> np.ndarray:
    """Undo the camera's response: linear radiance (up to scale) from pixel values in [0, 1].

    gamma:    a number g (the file stores I^(1/g), so I = c^g; 2.2 is typical) or ``"srgb"``.
    response: a tabulated inverse response, (N,) or (N, C): linear value at N equally spaced
              pixel values 0..1 (per channel if (N, C)), interpolated linearly.
    With neither, the image is returned unchanged (already linear).
    """
    image = np.asarray(image, np.float32)
    if gamma is not None and response is not None:
        raise InputError("linearize: give gamma or response, not both")
    if response is not None:
        r = np.asarray(response, np.float64)
        if r.ndim not in (1, 2) or r.shape[0] < 2 or np.any(np.diff(r, axis=0) < 0):
            raise InputError("linearize: response must be an increasing table (N,) or (N, C) with N >= 2")
        x = np.linspace(0.0, 1.0, r.shape[0])
        if r.ndim == 1:
            return np.interp(image, x, r).astype(np.float32)
        if image.shape[-1] != r.shape[1]:
            raise InputError(f"linearize: response has {r.shape[1]} channels, the image {image.shape[-1]}")
        return np.stack([np.interp(image[..., c], x, r[:, c]) for c in range(r.shape[1])], -1).astype(np.float32)
    if gamma is None:
        return image
    if isinstance(gamma, str):
        if gamma.lower() != "srgb":
            raise InputError(f"linearize: gamma must be a number or 'srgb', got {gamma!r}")
        return srgb_to_linear(image).astype(np.float32)
    if not float(gamma) > 0:
        raise InputError(f"linearize: gamma must be > 0, got {gamma}")
    return np.power(np.clip(image, 0.0, None), float(gamma)).astype(np.float32)


def read_response_table(path) -> np.ndarray:
    """A tabulated inverse response from a text file: N lines of 1 (grey) or C numbers, the linear
    value at N equally spaced pixel values 0..1, increasing."""
    path = Path(path)
    if not path.is_file():
        raise DataError(
            f"response table {path} not found: give a text file of N increasing linear values "
            "(one line per pixel value 0..1, one column per channel)"
        )
    try:
        table = np.loadtxt(path, dtype=np.float64)
    except ValueError as e:
        raise DataError(f"response table {path} is not a numeric table: {e}") from e
    if table.ndim == 2 and table.shape[1] == 1:
        table = table[:, 0]
    if (
        not np.isfinite(table).all()
        or table.ndim not in (1, 2)
        or table.shape[0] < 2
        or np.any(np.diff(table, axis=0) < 0)
    ):
        raise DataError(
            f"response table {path} must hold N >= 2 finite, increasing values per column "
            f"(got shape {table.shape}); fix the file"
        )
    return table


def apply_response(images, gamma=None, response=None, source="images") -> np.ndarray:
    """:func:`linearize`, with its complaints as DataErrors that name ``source``."""
    if gamma is None and response is None:
        return np.asarray(images, np.float32)
    try:
        return linearize(images, gamma=gamma, response=response)
    except ValueError as e:
        raise DataError(f"{source}: {e}") from e


def raw_valid(raw, saturation) -> np.ndarray | None:
    """(K, H, W) bool: pixels whose raw values (every channel) are below ``saturation`` (None: no test).
    Saturation is decided on the values as stored, before any response is undone."""
    if saturation is None:
        return None
    raw = np.asarray(raw)
    below = raw < float(saturation)
    return below if raw.ndim == 3 else np.all(below, axis=-1)
