"""Reading images as linear floats in [0, 1], keeping the precision of 16-bit files.

The common readers lose precision silently: imageio's default and ``skimage.io`` return 16-bit
RGB PNGs (DiLiGenT's format) as 8 bit, because Pillow has no 16-bit RGB mode.  Pillow's PNG
decoder does unfilter the 16-bit data correctly, it only keeps one byte of each sample when it
unpacks: ``RGB;16B`` keeps the high (first) byte of each big-endian sample and ``RGB;16L``, which
is meant for little-endian data, keeps the second byte, which here is the low byte.  Decoding
twice and joining the two gives the exact 16-bit values at C speed (:func:`read_png16`);
``pypng`` (pure Python, ~10× slower) is the fallback for layouts that trick does not cover.

Camera response: :func:`linearize` undoes a gamma curve, the sRGB curve or a tabulated response.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import png
from PIL import Image

from ..scene import DataError

__all__ = [
    "read_image",
    "read_png16",
    "png_bit_depth",
    "linearize",
    "srgb_to_linear",
    "read_response_table",
    "apply_response",
    "raw_valid",
]

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# Pillow's 16-bit PNG raw modes whose little-endian twin extracts the low byte of each sample.
_LOW_BYTE_RAWMODE = {"RGB;16B": "RGB;16L", "RGBA;16B": "RGBA;16L"}


def _require_file(path) -> Path:
    path = Path(path)
    if not path.is_file():
        raise DataError(f"image file {path} not found: check the path (and the list of file names that names it)")
    return path


def png_bit_depth(path) -> int:
    """Bits per sample from a PNG's IHDR chunk (8 or 16 for the images used here)."""
    with open(path, "rb") as f:
        head = f.read(33)
    if head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise DataError(f"{path} is not a PNG file (bad signature); re-save it as PNG or fix its extension")
    return int(head[24])


def read_png16(path) -> np.ndarray:
    """A 16-bit PNG as uint16 (H, W[, C]) with every bit kept (see the module docstring)."""
    path = _require_file(path)
    with Image.open(path) as im:
        if im.mode in ("I;16", "I;16B", "I;16L", "I"):  # 16-bit grey: Pillow keeps it whole
            return np.asarray(im).astype(np.uint16)
        tile = im.tile
        rawmode = tile[0].args if len(tile) == 1 else None
    if isinstance(rawmode, str) and rawmode in _LOW_BYTE_RAWMODE:
        with Image.open(path) as im:
            high = np.asarray(im)
        with Image.open(path) as im:
            im.tile = [im.tile[0]._replace(args=_LOW_BYTE_RAWMODE[rawmode])]
            low = np.asarray(im)
        return (high.astype(np.uint16) << 8) | low.astype(np.uint16)
    return _read_png16_pypng(path)


def _read_png16_pypng(path) -> np.ndarray:
    width, height, rows, info = png.Reader(filename=str(path)).asDirect()
    a = np.vstack([np.asarray(r, np.uint16) for r in rows])
    planes = info["planes"]
    return a.reshape(height, width, planes) if planes > 1 else a.reshape(height, width)


def _read_other(path: Path) -> np.ndarray:
    """TIFF (tifffile, any depth, float too), EXR (if a plugin is there), TGA/JPEG/8-bit PNG."""
    suffix = path.suffix.lower()
    try:
        if suffix in (".tif", ".tiff"):
            return np.asarray(iio.imread(path, plugin="tifffile"))
        if suffix == ".exr":
            with warnings.catch_warnings():  # imageio's probing of legacy plugins is noisy
                warnings.simplefilter("ignore", DeprecationWarning)
                return np.asarray(iio.imread(path))
        return np.asarray(iio.imread(path, plugin="pillow"))
    except DataError:
        raise
    except Exception as e:  # imageio raises many types; name the file and the fix
        hint = (
            " (EXR needs an OpenEXR-capable imageio plugin, e.g. imageio's freeimage backend)"
            if suffix == ".exr"
            else ""
        )
        raise DataError(f"cannot read image {path}: {e}{hint}; check the file is a valid image") from e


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
    """Read an image file as float32 in [0, 1] (integers scaled by their full range).

    PNG: 8 or 16 bit, 16 bit read exactly (:func:`read_png16`).  TIFF via tifffile (integer or
    float), TGA and JPEG via Pillow, EXR where an imageio plugin for it is installed.
    ``expect_16bit=True`` warns when a PNG holds only 8 bits (the data set promised 16, so the
    file was probably re-saved by an 8-bit tool).  Alpha channels are dropped.
    ``as_float=False`` returns the raw integer array instead.
    """
    path = _require_file(path)
    if path.suffix.lower() == ".png":
        depth = png_bit_depth(path)
        if depth == 16:
            a = read_png16(path)
        else:
            if expect_16bit:
                warnings.warn(
                    f"{path} is an {depth}-bit PNG where 16 bits were expected: precision is lost; "
                    "use the original 16-bit files",
                    stacklevel=2,
                )
            a = _read_other(path)
    else:
        a = _read_other(path)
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
        raise ValueError("linearize: give gamma or response, not both")
    if response is not None:
        r = np.asarray(response, np.float64)
        if r.ndim not in (1, 2) or r.shape[0] < 2 or np.any(np.diff(r, axis=0) < 0):
            raise ValueError("linearize: response must be an increasing table (N,) or (N, C) with N >= 2")
        x = np.linspace(0.0, 1.0, r.shape[0])
        if r.ndim == 1:
            return np.interp(image, x, r).astype(np.float32)
        if image.shape[-1] != r.shape[1]:
            raise ValueError(f"linearize: response has {r.shape[1]} channels, the image {image.shape[-1]}")
        return np.stack([np.interp(image[..., c], x, r[:, c]) for c in range(r.shape[1])], -1).astype(np.float32)
    if gamma is None:
        return image
    if isinstance(gamma, str):
        if gamma.lower() != "srgb":
            raise ValueError(f"linearize: gamma must be a number or 'srgb', got {gamma!r}")
        return srgb_to_linear(image).astype(np.float32)
    if not float(gamma) > 0:
        raise ValueError(f"linearize: gamma must be > 0, got {gamma}")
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
