"""Sensor noise for synthetic images: Gaussian, or signal dependent ("shot")."""

from __future__ import annotations

import numpy as np

from ..errors import InputError

__all__ = ["NOISE_KINDS", "add_noise"]

NOISE_KINDS = ("gaussian", "shot")


def add_noise(images, sigma: float, kind: str = "gaussian", rng=None):
    """Sensor noise, σ relative to the maximum of the whole stack M:
    ``'gaussian'``: I + σ·M·N(0, 1);  ``'shot'`` (Poisson-like, signal dependent):
    I + σ·sqrt(M·I)·N(0, 1), whose standard deviation is σ·M at the brightest pixel.
    Values are not clipped (the noise stays zero-mean)."""
    if kind not in NOISE_KINDS:
        raise InputError(f"noise_kind must be one of {NOISE_KINDS}, got {kind!r}")
    if sigma < 0:
        raise InputError(f"noise must be >= 0 (a fraction of the image maximum), got {sigma}")
    images = np.asarray(images, np.float64)
    if sigma == 0:
        return images
    rng = np.random.default_rng(0) if rng is None else rng
    m = float(images.max())
    std = sigma * m if kind == "gaussian" else sigma * np.sqrt(m * np.maximum(images, 0.0))
    return images + std * rng.standard_normal(images.shape)
