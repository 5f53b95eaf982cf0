"""Angular emission profiles f_spot(l) of a light (docs/model.md, "Lights"): isotropic, the
power lobe (−l·S)^e with a smooth cutoff, and the theatrical beam of Mitsuba and pbrt."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ...errors import InputError
from .._math import dot, safe_acos, safe_norm, safe_normalize, safe_pow, smoothstep
from .base import as_float, concrete, require


class Falloff(eqx.Module):
    """Angular emission profile f_spot(l) of a light; ``l`` points from the surface to the light."""

    def __call__(self, l):  # pragma: no cover - abstract
        raise NotImplementedError


class Isotropic(Falloff):
    """f = 1 (an isotropic point source)."""

    def __call__(self, l):
        return jnp.ones(l.shape[:-1], l.dtype)


class PowerFalloff(Falloff):
    """f = max(-l·S, 0)^e · smooth cutoff (an LED's emission lobe; docs/model.md, Lights:
    emission profiles).

    ``axis`` S (normalised on construction and again on use, so a fitted axis may drift in
    length), ``exponent`` e ≥ 0 (e = 0: isotropic).  The optional cutoff cos β makes f zero
    for -l·S ≤ ``cos_cutoff`` and rises to the full lobe over a band of width ``softness`` in
    cos θ above it (a C1 smoothstep, so gradients exist).  ``cos_cutoff = -1`` disables it.
    Gradients are finite everywhere, also at -l·S = 0 for 0 < e < 1 (see ``safe_pow``).
    """

    axis: Float[Array, "... 3"]
    exponent: Float[Array, "..."]
    cos_cutoff: Float[Array, "..."]
    softness: Float[Array, "..."]

    def __init__(self, axis, exponent=1.0, cos_cutoff=-1.0, softness=0.02):
        self.axis = safe_normalize(as_float(axis))
        self.exponent = as_float(exponent)
        self.cos_cutoff = as_float(cos_cutoff)
        self.softness = as_float(softness)
        require(safe_norm(as_float(axis)) > 0, "PowerFalloff axis must be a non-zero vector")
        require(
            self.exponent >= 0, f"PowerFalloff exponent must be >= 0 (0 = isotropic), got {concrete(self.exponent)}"
        )
        require(
            (self.cos_cutoff >= -1) & (self.cos_cutoff < 1),
            f"PowerFalloff cos_cutoff must be in [-1, 1) (-1 disables it), got {concrete(self.cos_cutoff)}",
        )
        require(self.softness > 0, f"PowerFalloff softness must be > 0, got {concrete(self.softness)}")

    def __call__(self, l):
        c = -dot(l, safe_normalize(self.axis))
        lobe = safe_pow(c, self.exponent)
        cut = smoothstep(self.cos_cutoff, self.cos_cutoff + self.softness, c)
        return lobe * jnp.where(self.cos_cutoff <= -1.0, 1.0, cut)


class BeamFalloff(Falloff):
    """The theatrical spot profile of Mitsuba (``profile='mitsuba'``: linear in θ) and pbrt
    (``'pbrt'``: smoothstep in cos θ): 1 for θ ≤ beam, 0 for θ ≥ cutoff, θ the angle between
    the axis S and -l.  Mitsuba 3 (``src/emitters/spot.cpp``, ``falloff_curve``):

        f = 1                                  for cos θ ≥ cos(beam),
        f = (cutoff - acos(cos θ))/(cutoff - beam)   in between,
        f = 0                                  for cos θ ≤ cos(cutoff).

    Its corners are rounded here over ``corner`` radians (a C1 quadratic blend, default 5 % of
    cutoff - beam; f departs from Mitsuba's by at most corner/(4·(cutoff - beam)), 0.0125 by
    default, and only within ``corner`` of the beam edge and the cutoff) so the profile has
    finite gradients everywhere, also at and beyond the cutoff (f = 0 there, slope 0); pbrt's
    smoothstep already has zero slope at both ends.  Angles in radians, 0 ≤ beam < cutoff ≤ π.
    """

    axis: Float[Array, "... 3"]
    beam: Float[Array, "..."]
    cutoff: Float[Array, "..."]
    corner: Float[Array, "..."]
    profile: str = eqx.field(static=True, default="mitsuba")

    def __init__(self, axis, beam, cutoff, profile="mitsuba", corner=None):
        if profile not in ("mitsuba", "pbrt"):
            raise InputError(f"BeamFalloff profile must be 'mitsuba' or 'pbrt', got {profile!r}")
        self.axis = safe_normalize(as_float(axis))
        self.beam = as_float(beam)
        self.cutoff = as_float(cutoff)
        self.corner = as_float(0.05 * (self.cutoff - self.beam) if corner is None else corner)
        self.profile = profile
        require(safe_norm(as_float(axis)) > 0, "BeamFalloff axis must be a non-zero vector")
        require(self.beam >= 0, f"BeamFalloff beam must be >= 0 radians, got {concrete(self.beam)}")
        require(self.cutoff <= np.pi, f"BeamFalloff cutoff must be <= π radians, got {concrete(self.cutoff)}")
        require(
            self.beam < self.cutoff,
            f"BeamFalloff beam ({concrete(self.beam)}) must be below cutoff ({concrete(self.cutoff)}); angles in radians",
        )
        require(
            (self.corner > 0) & (self.corner <= 0.5 * (self.cutoff - self.beam)),
            f"BeamFalloff corner must be in (0, (cutoff - beam)/2], got {concrete(self.corner)}",
        )

    def __call__(self, l):
        c = -dot(l, safe_normalize(self.axis))
        if self.profile == "pbrt":
            return smoothstep(jnp.cos(self.cutoff), jnp.cos(self.beam), c)
        theta = safe_acos(c)
        t = (self.cutoff - theta) / (self.cutoff - self.beam)  # 1 at beam, 0 at cutoff
        w = self.corner / (self.cutoff - self.beam)
        return _soft_clip01(t, w)


def _soft_clip01(t, w):
    """clip(t, 0, 1) with both corners replaced by quadratic blends of half-width w ≤ 1/2 (C1)."""
    lo = jnp.where(t < -w, 0.0, jnp.where(t < w, (t + w) ** 2 / (4 * w), t))
    s = 1.0 - t
    hi = jnp.where(s < -w, 0.0, jnp.where(s < w, (s + w) ** 2 / (4 * w), s))
    return jnp.where(t < 0.5, lo, 1.0 - hi)
