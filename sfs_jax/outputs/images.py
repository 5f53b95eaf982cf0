"""Images other tools open: PNG encodings of normals, albedo, mask and depth; float depth maps.

normals.png   RGB = (n' + 1)/2 of the normal n' in the viewer's frame, alpha = the mask;
              8 bit (quantisation: 0.17° mean angular error) or 16 bit (``output.normals_16bit``)
albedo.png    sRGB-encoded: the standard sRGB transfer function of the tone-mapped linear albedo
mask.png      8-bit grey, 255 inside the mask, 0 outside
depth.png     the depth through a colormap, transparent outside the mask
depth.tiff    float32 depth, NaN outside the mask
depth.exr     the same as one float channel ``Z``, when the optional OpenEXR is installed
"""

from __future__ import annotations

import math
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import png
import tifffile

__all__ = [
    "masked",
    "tone_map",
    "srgb_encode",
    "to_uint8",
    "to_uint16",
    "to_rgb",
    "normals_to_rgb",
    "normals_rgba",
    "mask_image",
    "colormap_rgba",
    "residual_rms",
    "contact_sheet",
    "save_png",
    "save_figure_map",
    "save_depth_float",
]


def masked(a, mask) -> np.ndarray:
    """float32 copy of ``a`` (H, W, ...) with NaN outside ``mask`` (H, W)."""
    a = np.array(a, np.float32)
    a[~np.asarray(mask, bool)] = np.nan
    return a


def tone_map(values, reference=None, percentile: float = 99.0) -> np.ndarray:
    """Linear values scaled so the ``percentile`` of the finite ``reference`` (default: the
    values) maps to 1, clipped to [0, 1]; non-finite values become 0."""
    v = np.asarray(values, np.float64)
    ref = v if reference is None else np.asarray(reference, np.float64)
    ref = ref[np.isfinite(ref)]
    top = float(np.percentile(ref, percentile)) if ref.size else 1.0
    top = top if top > 0 else (float(ref.max()) if ref.size and ref.max() > 0 else 1.0)
    out = np.clip(v / top, 0.0, 1.0)
    return np.where(np.isfinite(out), out, 0.0)


def srgb_encode(linear) -> np.ndarray:
    """The sRGB transfer function (IEC 61966-2-1) of linear values in [0, 1]:
    12.92·x up to 0.0031308, 1.055·x^(1/2.4) − 0.055 above."""
    x = np.clip(np.asarray(linear, np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)


def to_uint8(x) -> np.ndarray:
    return np.round(np.clip(x, 0.0, 1.0) * 255.0).astype(np.uint8)


def to_uint16(x) -> np.ndarray:
    return np.round(np.clip(x, 0.0, 1.0) * 65535.0).astype(np.uint16)


def to_rgb(a) -> np.ndarray:
    """(H, W) or (H, W, C) → (H, W, 3): grey is repeated, other channel counts than 3 averaged."""
    a = np.asarray(a)
    if a.ndim == 2:
        return np.repeat(a[..., None], 3, -1)
    if a.shape[-1] == 3:
        return a
    return np.repeat(np.nanmean(a, -1, keepdims=True), 3, -1)


def normals_to_rgb(normals, mask, background: float = 0.0) -> np.ndarray:
    """The usual normal-map colouring, RGB = (n' + 1)/2 with n' = (n_x, -n_y, -n_z) the normal
    in the viewer's frame (x right, y up, z towards the viewer): a sphere is bluish in the
    middle, red to the right, green at the top.  ``background`` (0 black, 1 white) outside
    ``mask``.  Returns float (H, W, 3) in [0, 1]."""
    n = np.asarray(normals, np.float64) * np.array([1.0, -1.0, -1.0])
    rgb = np.clip((n + 1.0) / 2.0, 0.0, 1.0)
    m = np.asarray(mask, bool)
    rgb[~m] = background
    return np.where(np.isfinite(rgb), rgb, background)


def normals_rgba(normals, mask, bits: int = 8) -> np.ndarray:
    """:func:`normals_to_rgb` with the mask as alpha (opaque inside, transparent and black
    outside): uint8 (``bits`` 8) or uint16 (``bits`` 16), (H, W, 4)."""
    alpha = np.asarray(mask, np.float64)[..., None]
    rgba = np.concatenate([normals_to_rgb(normals, mask), alpha], -1)
    return to_uint16(rgba) if bits == 16 else to_uint8(rgba)


def mask_image(mask) -> np.ndarray:
    """The mask as 8-bit grey: 255 inside, 0 outside."""
    return np.where(np.asarray(mask, bool), 255, 0).astype(np.uint8)


def colormap_rgba(values, cmap: str = "viridis") -> np.ndarray:
    """A scalar map (H, W) through a matplotlib colormap over its finite range (the minimum,
    e.g. the nearest depth, darkest), uint8 RGBA with alpha 0 (and black) where it is NaN."""
    # lazy: matplotlib adds 0.65-0.85 s to this module's 3-4 s import; only the PNG writers need it
    import matplotlib

    v = np.asarray(values, np.float64)
    ok = np.isfinite(v)
    lo, hi = (float(v[ok].min()), float(v[ok].max())) if ok.any() else (0.0, 1.0)
    t = (v - lo) / (hi - lo) if hi > lo else np.zeros_like(v)
    rgba = matplotlib.colormaps[cmap](np.where(ok, t, 0.0))
    rgba[~ok] = 0.0
    return to_uint8(rgba)


def residual_rms(predicted, observed, mask) -> np.ndarray:
    """Per-pixel RMS of predicted − observed over the image stack (and channels), sqrt(mean_k
    (Î_k - I_k)²): (K, H, W[, C]) → (H, W), NaN outside ``mask``."""
    r = np.asarray(predicted, np.float64) - np.asarray(observed, np.float64)
    axes = (0,) if r.ndim == 3 else (0, 3)
    rms = np.sqrt(np.mean(r * r, axis=axes))
    rms[~np.asarray(mask, bool)] = np.nan
    return rms


def contact_sheet(images, max_images: int = 16, gap: int = 2) -> np.ndarray:
    """Up to ``max_images`` images (K, H, W[, C]) tiled on a near-square grid with ``gap``
    black pixels between tiles, tone-mapped together by their 99th percentile (so relative
    brightness is kept); uint8 (rows, cols[, 3])."""
    im = np.asarray(images, np.float64)[:max_images]
    if im.ndim == 4 and im.shape[-1] != 3:
        im = im.mean(-1)
    k, h, w = im.shape[:3]
    cols = int(math.ceil(math.sqrt(k)))
    rows = int(math.ceil(k / cols))
    sheet = np.zeros((rows * h + (rows - 1) * gap, cols * w + (cols - 1) * gap) + im.shape[3:])
    scaled = tone_map(im)
    for i in range(k):
        r, c = divmod(i, cols)
        sheet[r * (h + gap) : r * (h + gap) + h, c * (w + gap) : c * (w + gap) + w] = scaled[i]
    return to_uint8(sheet)


# --------------------------------------------------------------------------- files


def save_png(path: Path, image):
    """An 8-bit (uint8) or 16-bit (uint16) grey, grey+alpha, RGB or RGBA PNG."""
    image = np.asarray(image)
    if image.dtype != np.uint16:
        iio.imwrite(path, image, extension=".png")
        return
    h, w = image.shape[:2]
    c = 1 if image.ndim == 2 else image.shape[2]
    writer = png.Writer(w, h, bitdepth=16, greyscale=c < 3, alpha=c in (2, 4))
    with open(path, "wb") as fh:
        writer.write(fh, image.reshape(h, w * c))


def save_figure_map(path: Path, values, title: str, colorbar_label: str, cmap: str = "magma"):
    """A scalar map with a colorbar and a title, rendered off-screen (matplotlib's Agg canvas
    via the object API: no pyplot, so the caller's backend and figures are untouched)."""
    # lazy: matplotlib adds 0.65-0.85 s to this module's 3-4 s import; only the PNG writers need it
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    v = np.ma.masked_invalid(np.asarray(values, np.float64))
    h, w = v.shape
    fig = Figure(figsize=(5.0, 5.0 * h / w + 0.6), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    im = ax.imshow(v, cmap=cmap, interpolation="nearest")
    ax.set_title(title, fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])
    fig.colorbar(im, ax=ax, label=colorbar_label)
    fig.savefig(path, format="png", bbox_inches="tight")


def save_depth_float(folder: Path, depth, mask) -> list[str]:
    """``depth.tiff`` (float32, NaN outside ``mask``) and, when the optional OpenEXR package is
    installed (``pip install sfs_jax[exr]``), ``depth.exr`` (one float channel ``Z``).  Returns
    the names written."""
    z = masked(depth, mask)
    tifffile.imwrite(folder / "depth.tiff", z, photometric="minisblack")
    try:
        import OpenEXR  # optional extra [exr]: without it no depth.exr, and no error
    except ImportError:
        return ["depth.tiff"]
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {"Z": z}) as f:
        f.write(str(folder / "depth.exr"))
    return ["depth.tiff", "depth.exr"]
