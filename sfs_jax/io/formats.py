"""Image file formats: one decoder per format, each returning the pixels as the file stores them.

- PNG, by imagecodecs (libpng): uint8 or uint16, grey, RGB, with alpha; palette and 1/2/4-bit
  grey expanded to 8 bit.
- Radiance HDR (``.hdr``, RGBE, flat or run-length encoded), by imagecodecs: float32 RGB.
- TIFF, by tifffile: uint8, uint16 or float32, as stored.
- OpenEXR, by the ``OpenEXR`` package (extra ``[exr]``): float32 (half and float channels).
- Camera RAW and DNG, by rawpy (LibRaw, extra ``[raw]``): linear uint16 camera RGB
  (:func:`decode_raw`).
- JPEG, TGA and other formats, by imageio's Pillow plugin: uint8.

HDR, EXR and float TIFF hold linear radiance. A file that its decoder cannot read (truncated or
corrupt) gives a DataError naming the file. A missing optional reader gives a one-line
DataError naming the extra to install.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
from pathlib import Path

import imagecodecs
import imageio.v3 as iio
import numpy as np
import tifffile

from ..scene import DataError

__all__ = [
    "decode",
    "decode_png",
    "decode_hdr",
    "rgbe_to_centre",
    "decode_tiff",
    "decode_exr",
    "exr_channels_to_array",
    "decode_raw",
    "native_stderr_held",
    "decode_other",
    "missing_extra",
    "RAW_SUFFIXES",
    "IMAGE_SUFFIXES",
]

RAW_SUFFIXES = (".dng", ".cr2", ".cr3", ".nef", ".nrw", ".arw", ".raf", ".orf", ".rw2", ".pef", ".srw")
IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".exr", ".hdr", ".jpg", ".jpeg", ".tga") + RAW_SUFFIXES


def missing_extra(path, extra: str, package: str) -> DataError:
    """The one-line error for a file whose optional reader is not installed."""
    return DataError(f"reading {path} needs the optional package {package}: pip install 'sfs_jax[{extra}]'")


def decode_png(path: Path) -> np.ndarray:
    """A PNG as uint8 or uint16 (H, W[, C]), every bit of a 16-bit file kept."""
    return imagecodecs.png_decode(path.read_bytes())


def rgbe_to_centre(rgb: np.ndarray) -> np.ndarray:
    """RGBE values decoded as m·2^(e−136) (imagecodecs, after Walter's ``rgbe.c``) moved to the
    centre of their quantisation step, (m + ½)·2^(e−136), as Radiance's own ``colr_color`` reads
    them: the writers floor, so the step's bottom is biased low by up to 1/256 of the value.
    The step 2^(e−136) is 2^(k−8) for the largest channel's binary exponent k (its m ≥ 128)."""
    rgb = np.asarray(rgb, np.float32)
    largest = rgb.max(axis=-1, keepdims=True)
    half_step = np.ldexp(np.float32(1.0), np.frexp(largest)[1] - 9)
    return np.where(largest > 0, rgb + half_step, 0.0).astype(np.float32)  # black (e = 0) stays 0


def decode_hdr(path: Path) -> np.ndarray:
    """A Radiance RGBE file (``-Y H +X W``, flat or run-length encoded) as float32 RGB radiance,
    each value at the centre of its quantisation step (:func:`rgbe_to_centre`)."""
    return rgbe_to_centre(imagecodecs.rgbe_decode(path.read_bytes()))


def decode_tiff(path: Path) -> np.ndarray:
    """The first image of a TIFF as stored (H, W[, C]); planar (C, H, W) files are made (H, W, C)."""
    with tifffile.TiffFile(path) as tif:
        page = tif.pages.first
        a = page.asarray()
        if page.axes[0] == "S":
            a = np.moveaxis(a, 0, -1)
    return a


def exr_channels_to_array(channels: dict, path) -> np.ndarray:
    """EXR channels {name: (H, W)} as float32: R, G, B stacked (H, W, 3), else Y, else the only one."""
    if all(c in channels for c in "RGB"):
        return np.stack([channels[c] for c in "RGB"], axis=-1).astype(np.float32)
    if "Y" in channels:
        return np.asarray(channels["Y"], np.float32)
    if len(channels) == 1:
        (only,) = channels.values()
        return np.asarray(only, np.float32)
    raise DataError(f"EXR {path} has channels {sorted(channels)}: give R, G, B or a single (Y) channel")


@contextlib.contextmanager
def native_stderr_held():
    """Hold what C libraries (OpenEXR, LibRaw) write to file descriptor 2 while they decode: a
    corrupt file then gets one line (the DataError), and a decode that succeeds passes their
    messages on."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 2)
        ok = False
        try:
            yield
            ok = True
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            if ok:
                held.seek(0)
                if text := held.read():
                    os.write(2, text)


def decode_exr(path: Path) -> np.ndarray:
    """An OpenEXR image's R, G, B (or Y) channels as float32 linear radiance."""
    try:
        import OpenEXR  # optional extra [exr]: imported only when an EXR file is read
    except ImportError:
        raise missing_extra(path, "exr", "openexr") from None
    with native_stderr_held(), OpenEXR.File(str(path), separate_channels=True) as f:
        channels = {name: ch.pixels for name, ch in f.channels().items()}
    return exr_channels_to_array(channels, path)


def decode_raw(path: Path) -> np.ndarray:
    """A camera RAW/DNG file as linear uint16 RGB (H, W, 3), demosaiced by LibRaw.

    Proportional to the irradiance: black level subtracted and the white level mapped to 65535
    (LibRaw's defaults), gamma 1, no automatic brightening, and no raising of the white level to
    the brightest pixel (``adjust_maximum_thr=0``: LibRaw's default does that per image, which
    would scale bright and dark images differently).  The camera's as-shot white balance is
    applied; the colours stay in the camera's own RGB (no colour matrix, which mixes channels
    and clips the negative values it makes).  The image is turned as the file's orientation
    flag says."""
    try:
        import rawpy  # optional extra [raw]: imported only when a RAW file is read
    except ImportError:
        raise missing_extra(path, "raw", "rawpy") from None
    with native_stderr_held(), rawpy.imread(str(path)) as raw:
        return raw.postprocess(
            gamma=(1, 1),
            no_auto_bright=True,
            output_bps=16,
            use_camera_wb=True,
            output_color=rawpy.ColorSpace.raw,
            adjust_maximum_thr=0.0,
        )


def decode_other(path: Path) -> np.ndarray:
    """JPEG, TGA and any other format Pillow knows, through imageio."""
    return np.asarray(iio.imread(path, plugin="pillow"))


DECODERS = {
    ".png": decode_png,
    ".hdr": decode_hdr,
    ".tif": decode_tiff,
    ".tiff": decode_tiff,
    ".exr": decode_exr,
    **{s: decode_raw for s in RAW_SUFFIXES},
}


def decode(path) -> np.ndarray:
    """The pixels of an image file as stored, chosen by its suffix (see the module docstring)."""
    path = Path(path)
    decoder = DECODERS.get(path.suffix.lower(), decode_other)
    try:
        return np.asarray(decoder(path))
    except DataError:
        raise
    except Exception as e:  # every library raises its own types (PngError, TiffFileError, RuntimeError...)
        raise DataError(
            f"cannot read image {path}: the file is truncated or corrupt, or not a {path.suffix} file "
            f"({type(e).__name__}: {' '.join(str(e).split())}); copy or export it again"
        ) from e
