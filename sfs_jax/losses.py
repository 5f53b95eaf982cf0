"""Robust losses and smoothness priors in least-squares form (docs/model.md, Energy: robust
loss, smoothness priors).

The Geman–McClure penalty ρ_η(x) = x²/(η² + x²) is written as the residual
x/sqrt(η² + x²), whose square is ρ and which is smooth at 0.  ``eta=None`` gives plain L2
(the residual x itself), used to warm-start robust fits.
"""

from __future__ import annotations

import jax.numpy as jnp

from .model.geometry import shift

__all__ = [
    "geman_mcclure_residual",
    "loss_switch",
    "robust_residual",
    "switched_residual",
    "geman_mcclure",
    "edge_differences",
    "smoothness_residuals",
]


def geman_mcclure(x, eta):
    """ρ_η(x) = x²/(η² + x²)."""
    return jnp.square(geman_mcclure_residual(x, eta))


def geman_mcclure_residual(x, eta):
    """x/sqrt(η² + x²): the least-squares residual whose square is ρ_η(x).

    With t = x/η it is t/sqrt(1 + t²) for |t| ≤ 1 and sign(t)/sqrt(1 + 1/t²) beyond, so that
    neither it nor its derivative overflows: written directly, x² is infinite in float32 for
    |x| > 1.8e19 (an albedo run off to exp(80) where every observation of a pixel is an
    outlier), x/∞ gives 0 instead of ±1 and the derivative x·x·∞^(-3/2) gives NaN."""
    return switched_residual(x, 1.0 / eta, 1.0 / eta)


def switched_residual(x, inv_eta, gain):
    """gain · x / sqrt(1 + (x · inv_eta)²): the Geman–McClure residual x/sqrt(η² + x²) with
    inv_eta = gain = 1/η, and the plain residual x (L2, exactly) with inv_eta = 0, gain = 1.
    Both losses in one traced form, so an L2 stage and a robust stage run one compiled
    program.  With t = x · inv_eta the far branch |t| > 1 is written sign(t)/sqrt(1 + 1/t²) so that
    neither the value nor its derivative overflows (see :func:`geman_mcclure_residual`)."""
    t = x * inv_eta
    small = jnp.abs(t) <= 1.0
    xs = jnp.where(small, x, 0.0)
    tl = jnp.where(small, 1.0, t)
    far = gain / jnp.where(inv_eta > 0, inv_eta, 1.0)  # 1 for Geman–McClure; |t| > 1 needs inv_eta > 0
    return jnp.where(
        small,
        gain * xs / jnp.sqrt(1.0 + jnp.square(xs * inv_eta)),
        far * jnp.sign(tl) / jnp.sqrt(1.0 + jnp.square(1.0 / tl)),
    )


def loss_switch(eta) -> tuple[float, float]:
    """(inv_eta, gain) of :func:`switched_residual`: (1/η, 1/η) for Geman–McClure at η, (0, 1)
    for L2 (``eta`` None)."""
    return (0.0, 1.0) if eta is None else (1.0 / float(eta), 1.0 / float(eta))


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
    λ Σ_i Σ_{j∈N(i)} ρ(a_j - a_i)/d_ji (docs/model.md, Energy: smoothness priors), which visits
    every edge twice.
    ``distances`` are the (right, down) neighbour distances of
    :func:`sfs_jax.model.geometry.neighbour_distances` (inf outside the mask)."""
    res = []
    for diff, d in zip(edge_differences(field, mask), distances):
        finite = jnp.isfinite(d)
        w = jnp.where(finite, jnp.sqrt(2.0 * lam / jnp.where(finite, d, 1.0)), 0.0)
        if field.ndim == 3:
            w = w[..., None]
        res.append(w * robust_residual(diff, eta))
    return tuple(res)
