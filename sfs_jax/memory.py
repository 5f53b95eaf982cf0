"""Memory known before it is spent: the peak resident memory of generating a synthetic scene
and of a fit, estimated from pixels × images × channels, and a one-line refusal when it would
not fit in the memory available.

The estimates are linear models measured on this project's fits (peak RSS of ``sfs-jax fit``
at several sizes and light counts, ``benchmarks/memory.py``): a fixed part (Python, JAX, the
compiled programs) and a part per pixel·image value.  They err on the large side.
"""

from __future__ import annotations

import os

from .errors import InputError

__all__ = [
    "BASE_BYTES",
    "FIT_BYTES_PER_VALUE",
    "FIT_BYTES_PER_PIXEL",
    "SYNTHETIC_BYTES_PER_VALUE",
    "SYNTHETIC_BASE_BYTES",
    "available_bytes",
    "fit_peak_bytes",
    "synthetic_peak_bytes",
    "check_fits_in_memory",
    "gib",
]

#: Python, JAX and the compiled programs of a fit (peak RSS of 64²×8 and 128²×8 fits: 1.15 and 1.36 GiB; up to
#: 128² the compile's own memory, not the arrays, sets the peak)
BASE_BYTES = 1.4 * 2**30
#: a fit's working arrays per image value (pixel × image × channel): images, weights,
#: predictions, residuals, Jacobian blocks of the structured LM (measured: 350 B from 256²×8 to
#: 256²×32 lights)
FIT_BYTES_PER_VALUE = 450.0
#: per grid pixel: depth, albedo, the normal-equation stencils and the multigrid hierarchy
FIT_BYTES_PER_PIXEL = 2000.0
#: rendering a synthetic stack: the renderer's intermediates per value (measured: 27 B at
#: 512²×64 and 1024²×32 lights, above 190 MiB for Python and JAX)
SYNTHETIC_BYTES_PER_VALUE = 32.0
SYNTHETIC_BASE_BYTES = 0.25 * 2**30


def gib(n_bytes: float) -> str:
    return f"{n_bytes / 2**30:.1f} GiB"


def available_bytes() -> float:
    """Memory available to a new allocation: Linux's MemAvailable, else the physical memory."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024.0
    except OSError:  # pragma: no cover - not Linux
        pass
    try:
        return float(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):  # pragma: no cover
        return float("inf")


def synthetic_peak_bytes(height: int, width: int, num_lights: int, channels: int = 1) -> float:
    """Peak memory of rendering a synthetic scene of K images of H×W×C."""
    return SYNTHETIC_BASE_BYTES + SYNTHETIC_BYTES_PER_VALUE * height * width * num_lights * channels


def fit_peak_bytes(pixels: int, num_images: int, channels: int = 1) -> float:
    """Peak memory of a fit of ``pixels`` grid pixels (the mask's bounding box) and K images."""
    return BASE_BYTES + FIT_BYTES_PER_VALUE * pixels * num_images * channels + FIT_BYTES_PER_PIXEL * pixels


def check_fits_in_memory(need: float, what: str, advice: str, available: float | None = None) -> None:
    """Refuse (one line) what needs more than 90 % of the available memory."""
    have = available_bytes() if available is None else available
    if need > 0.9 * have:
        raise InputError(f"{what} needs about {gib(need)} of memory, {gib(have)} available: {advice}")
