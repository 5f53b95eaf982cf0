"""Synthetic albedo maps (H, W), or (H, W, C) for colour: uniform, smooth random blobs, a checkerboard."""

from __future__ import annotations

import numpy as np

__all__ = ["uniform_albedo", "blob_albedo", "checker_albedo", "ALBEDOS"]


def _tints(channels: int | None):
    """Per-channel scale of a grey map: None → no channel axis; C → C tints from 1 down to 0.7."""
    return None if channels is None else np.linspace(1.0, 0.7, channels)


def uniform_albedo(height: int, width: int, value: float = 0.7, channels: int | None = None, rng=None):
    """Constant albedo (H, W), or (H, W, C) with channel tints."""
    a = np.full((height, width), float(value))
    t = _tints(channels)
    return a if t is None else a[..., None] * t


def blob_albedo(
    height: int,
    width: int,
    rng=None,
    num_blobs: int = 10,
    low: float = 0.3,
    high: float = 0.9,
    channels: int | None = None,
):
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


def checker_albedo(
    height: int,
    width: int,
    squares: int = 8,
    low: float = 0.3,
    high: float = 0.8,
    channels: int | None = None,
    rng=None,
):
    """Checkerboard of ``squares`` × ``squares`` cells alternating between ``low`` and ``high``."""
    v, u = np.mgrid[0:height, 0:width]
    cell = ((u * squares) // width + (v * squares) // height) % 2
    a = np.where(cell == 0, float(low), float(high))
    t = _tints(channels)
    return a if t is None else a[..., None] * t


ALBEDOS = {"uniform": uniform_albedo, "blobs": blob_albedo, "checker": checker_albedo}
