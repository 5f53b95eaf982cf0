"""Robust losses and smoothness priors in least-squares form (DESIGN.md, "The fit").

The Geman–McClure penalty ρ_η(x) = x²/(η² + x²) is written as the residual
x/sqrt(η² + x²), whose square is ρ and which is smooth at 0.  ``eta=None`` gives plain L2
(the residual x itself), used to warm-start robust fits.
"""

from __future__ import annotations

import jax.numpy as jnp

from .geometry import shift

__all__ = ["geman_mcclure_residual", "robust_residual", "geman_mcclure", "edge_differences", "smoothness_residuals"]


def geman_mcclure(x, eta):
    """ρ_η(x) = x²/(η² + x²)."""
    return x * x / (eta * eta + x * x)


def geman_mcclure_residual(x, eta):
    """x/sqrt(η² + x²): the least-squares residual whose square is ρ_η(x)."""
    return x / jnp.sqrt(eta * eta + x * x)


def robust_residual(x, eta=None):
    """Geman–McClure residual for ``eta`` > 0, the plain residual x for ``eta=None``."""
    return x if eta is None else geman_mcclure_residual(x, eta)


def edge_differences(field, mask):
    """Differences a_j - a_i to the right and lower 4-neighbours, each (H, W[, C]),
    zero where the pair is not inside the mask."""
    out = []
    for du, dv in ((1, 0), (0, 1)):
        ok = mask & shift(mask, du, dv, False)
        if field.ndim == 3:
            ok = ok[..., None]
        out.append(jnp.where(ok, shift(field, du, dv) - field, 0.0))
    return tuple(out)


def smoothness_residuals(field, mask, distances, lam, eta=None):
    """Prior residuals sqrt(2λ/d_ji) · ρ-residual(a_j - a_i) over 4-neighbour edges.

    Each unordered edge appears once with weight 2λ, so the squared sum equals the energy
    λ Σ_i Σ_{j∈N(i)} ρ(a_j - a_i)/d_ji of DESIGN.md, which visits every edge twice.
    ``distances`` are the (right, down) neighbour distances of
    :func:`sfs_jax.geometry.neighbour_distances` (inf outside the mask)."""
    res = []
    for diff, d in zip(edge_differences(field, mask), distances):
        finite = jnp.isfinite(d)
        w = jnp.where(finite, jnp.sqrt(2.0 * lam / jnp.where(finite, d, 1.0)), 0.0)
        if field.ndim == 3:
            w = w[..., None]
        res.append(w * robust_residual(diff, eta))
    return tuple(res)
