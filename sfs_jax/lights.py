"""Light models (DESIGN.md, "Lights"), all in the camera frame.

Each light is a small :class:`equinox.Module` pytree with two methods shared by all lights:

``irradiance(points, normals)``
    E at surface points X (..., 3) with unit normals n (..., 3): shape (...,) (or (..., C) for
    coloured spherical-harmonic lighting).
``specular_source(points)``
    ``(l, e)``: the unit direction towards the light (..., 3) and its unshadowed intensity
    factor E' = I0 · f_spot / att(r) (...,), used by the specular lobes and by cast shadows.
    Distant lighting without a direction (hemisphere, spherical harmonics) returns e = 0.

A rig of K lights of one kind is one module whose array leaves carry a leading axis K; the
renderer maps over it with :func:`jax.vmap` (see :func:`stack`).

Models: :class:`DirectionalLight`, :class:`PointLight` (with :class:`PowerFalloff` or
:class:`BeamFalloff`), :class:`SphereLight` (Snyder's sub-hemispherical closed form,
:func:`sphere_cap_irradiance`), :class:`DiscLight` (ring quadrature), :class:`PolygonLight`
(Lambert's formula), :class:`HemisphereLight` and :class:`SHLight` (order-2 spherical harmonics,
:func:`sh_project_cap`).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._math import (
    dot,
    eps_for,
    safe_acos,
    safe_norm,
    safe_normalize,
    safe_pow,
    safe_sqrt,
    smoothstep,
)

__all__ = [
    "Light",
    "Falloff",
    "Isotropic",
    "PowerFalloff",
    "BeamFalloff",
    "DirectionalLight",
    "PointLight",
    "SphereLight",
    "DiscLight",
    "PolygonLight",
    "HemisphereLight",
    "SHLight",
    "sphere_cap_irradiance",
    "small_cap_irradiance",
    "hemisphere_constant",
    "hemisphere_cosine",
    "lambert_polygon",
    "sh_basis",
    "sh_irradiance",
    "sh_project_cap",
    "SH_CLAMPED_COSINE",
    "attenuation",
    "stack",
    "num_lights",
    "area_point_limit",
]


def _f(x):
    return jnp.asarray(x, dtype=jnp.result_type(float))


def _concrete(x):
    """``x`` as a NumPy array, or None while it is traced (then checks wait for concrete values)."""
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def _require(ok, message: str):
    """Raise ``ValueError(message)`` unless ``ok`` holds (skipped for traced values)."""
    ok = _concrete(ok)
    if ok is not None and not bool(np.all(ok)):
        raise ValueError(message)


# --------------------------------------------------------------------------- helpers


def attenuation(r, coeffs):
    """att(r) = a + b·r + c·r² with ``coeffs = (a, b, c)``; (0, 0, 1) is the physical r².

    Floored at a tiny positive number, so a point exactly at the light gives a large finite
    factor (multiplied there by n·l = 0) rather than 0/0."""
    a, b, c = coeffs[..., 0], coeffs[..., 1], coeffs[..., 2]
    att = a + b * r + c * r * r
    return jnp.maximum(att, eps_for(r))


def _check_attenuation(coeffs):
    _require(coeffs.shape[-1:] == (3,), f"attenuation must be (a, b, c), got shape {coeffs.shape}")
    _require(coeffs >= 0, f"attenuation coefficients (a, b, c) must be >= 0, got {_concrete(coeffs)}")
    _require(jnp.sum(coeffs, -1) > 0, "attenuation (a, b, c) must not be all zero; use (0, 0, 1) for r²")


def to_light(position, points):
    """Unit direction l = (P - X)/r and distance r from points X to a light at P."""
    d = position - points
    r = safe_norm(d)
    return safe_normalize(d), r


def stack(lights: list) -> "Light":
    """Stack K lights of one class into one module with a leading axis K."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *lights)


def num_lights(lights: "Light") -> int:
    leaves = jax.tree.leaves(lights)
    return int(leaves[0].shape[0]) if leaves and leaves[0].ndim > 0 else 1


def _clamp(x, lo, hi):
    """clip(x, lo, hi) whose derivative is 1 (not clip's ½) exactly at the bounds."""
    return jnp.where(x > hi, hi, jnp.where(x < lo, lo, x))


def _clip_cos(x):
    return _clamp(x, -1.0, 1.0)


# --------------------------------------------------------------------------- falloff


class Falloff(eqx.Module):
    """Angular emission profile f_spot(l) of a light; ``l`` points from the surface to the light."""

    def __call__(self, l):  # pragma: no cover - abstract
        raise NotImplementedError


class Isotropic(Falloff):
    """f = 1 (an isotropic point source)."""

    def __call__(self, l):
        return jnp.ones(l.shape[:-1], l.dtype)


class PowerFalloff(Falloff):
    """f = max(-l·S, 0)^e · smooth cutoff (an LED's emission lobe, DESIGN.md).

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
        self.axis = safe_normalize(_f(axis))
        self.exponent = _f(exponent)
        self.cos_cutoff = _f(cos_cutoff)
        self.softness = _f(softness)
        _require(safe_norm(_f(axis)) > 0, "PowerFalloff axis must be a non-zero vector")
        _require(self.exponent >= 0, f"PowerFalloff exponent must be >= 0 (0 = isotropic), got {_concrete(self.exponent)}")
        _require((self.cos_cutoff >= -1) & (self.cos_cutoff < 1),
                 f"PowerFalloff cos_cutoff must be in [-1, 1) (-1 disables it), got {_concrete(self.cos_cutoff)}")
        _require(self.softness > 0, f"PowerFalloff softness must be > 0, got {_concrete(self.softness)}")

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
            raise ValueError(f"BeamFalloff profile must be 'mitsuba' or 'pbrt', got {profile!r}")
        self.axis = safe_normalize(_f(axis))
        self.beam = _f(beam)
        self.cutoff = _f(cutoff)
        self.corner = _f(0.05 * (self.cutoff - self.beam) if corner is None else corner)
        self.profile = profile
        _require(safe_norm(_f(axis)) > 0, "BeamFalloff axis must be a non-zero vector")
        _require(self.beam >= 0, f"BeamFalloff beam must be >= 0 radians, got {_concrete(self.beam)}")
        _require(self.cutoff <= np.pi, f"BeamFalloff cutoff must be <= π radians, got {_concrete(self.cutoff)}")
        _require(self.beam < self.cutoff,
                 f"BeamFalloff beam ({_concrete(self.beam)}) must be below cutoff ({_concrete(self.cutoff)}); angles in radians")
        _require((self.corner > 0) & (self.corner <= 0.5 * (self.cutoff - self.beam)),
                 f"BeamFalloff corner must be in (0, (cutoff - beam)/2], got {_concrete(self.corner)}")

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


# --------------------------------------------------------------------------- lights


class Light(eqx.Module):
    """Base class: a light source in the camera frame."""

    def irradiance(self, points, normals):  # pragma: no cover - abstract
        raise NotImplementedError

    def specular_source(self, points):  # pragma: no cover - abstract
        raise NotImplementedError


class DirectionalLight(Light):
    """E = E0 · max(n·l, 0) with a fixed unit direction l (towards the light)."""

    direction: Float[Array, "... 3"]
    intensity: Float[Array, "..."]

    def __init__(self, direction, intensity=1.0):
        self.direction = safe_normalize(_f(direction))
        self.intensity = _f(intensity)

    def irradiance(self, points, normals):
        return self.intensity * jnp.maximum(dot(normals, self.direction), 0.0)

    def specular_source(self, points):
        l = jnp.broadcast_to(self.direction, points.shape)
        return l, jnp.broadcast_to(self.intensity, points.shape[:-1])


class PointLight(Light):
    """E = I0 · f_spot(l) · max(n·l, 0) / att(r)  (DESIGN.md, point light with attenuation)."""

    position: Float[Array, "... 3"]
    intensity: Float[Array, "..."]
    attenuation: Float[Array, "... 3"]
    falloff: Falloff

    def __init__(self, position, intensity=1.0, attenuation=(0.0, 0.0, 1.0), falloff=None):
        self.position = _f(position)
        self.intensity = _f(intensity)
        self.attenuation = _f(attenuation)
        self.falloff = Isotropic() if falloff is None else falloff
        _check_attenuation(self.attenuation)

    def specular_source(self, points):
        l, r = to_light(self.position, points)
        return l, self.intensity * self.falloff(l) / attenuation(r, self.attenuation)

    def irradiance(self, points, normals):
        l, e = self.specular_source(points)
        return e * jnp.maximum(dot(normals, l), 0.0)


# --------------------------------------------------------------------------- sphere light
#
# Snyder's band formula (DESIGN.md), rewritten without its ill-conditioned pieces.  With
# c = cos ω, s = sin ω, sσ = sin σ, cσ = cos σ and q = sqrt(sin²σ - cos²ω) (> 0 inside the band
# |c| < sσ), DESIGN.md's γ = asin(cσ/s) has cos γ = q/s, sin γ = cσ/s, and
#   sqrt(sin²σ - cos²γ) = |c| cσ / s,    asin(cos γ / sσ) = atan2(q, |c| cσ),
# so G - H (ω ≤ π/2) and G + H (ω ≥ π/2) collapse into one expression for both halves:
#   π I_sub = c sσ² atan2(q, -c cσ) - cσ q + atan2(q, cσ)
# (the form of Lagarde & de Rousiers' "illuminanceSphereOrDisk").  Divided by sσ² and with
# atan(z) - z, z = q/cσ, evaluated by its series for small z, no term cancels catastrophically
# at small σ: the float32 result keeps ~1e-6 relative accuracy down to σ = 1e-6, so the
# small-cap limit (:func:`small_cap_irradiance`) is a check, not a branch.  The derivatives are
# given in closed form (custom JVPs, first and second order): the infinite slopes of q at the
# seams |c| = sσ cancel analytically (∂(π I)/∂q = 0), which autodiff would only find as ∞·0.


def _atan_minus_id(z):
    """atan(z) - z for z ≥ 0, without cancellation at small z (odd series below z = 1/4)."""
    small = z < 0.25
    zs = jnp.where(small, z, 0.0)
    w = zs * zs
    series = jnp.zeros_like(zs)
    for k in range(14, 0, -1):  # z³ Σ_k (-w)^(k-1) (-1)/(2k+1); 0.25^28 is below float64 resolution
        series = (-1.0) ** k / (2 * k + 1) + w * series
    zl = jnp.where(small, 1.0, z)
    return jnp.where(small, zs * w * series, jnp.arctan(zl) - zl)


def _band_parts(c, ss):
    """cσ, q, sin²ω for a point inside the band |c| < sσ."""
    cs = safe_sqrt((1.0 - ss) * (1.0 + ss))
    q = safe_sqrt((ss - c) * (ss + c))
    s2 = (1.0 - c) * (1.0 + c)
    return cs, q, s2


def _nonzero(x):
    return jnp.where(x > 0, x, 1.0)


@jax.custom_jvp
def _band(c, ss):
    """N = π I_sub / sin²σ inside the band |c| < sσ (see the comment above)."""
    cs, q, _ = _band_parts(c, ss)
    small = q < 0.5 * cs
    z = q / jnp.where(small, cs, 1.0)
    near = z + _atan_minus_id(jnp.where(small, z, 0.0)) / ss**2
    far = (jnp.arctan2(q, cs) - q * cs) / ss**2
    return c * jnp.arctan2(q, -c * cs) + jnp.where(small, near, far)


@jax.custom_jvp
def _band_dc(c, ss):
    """∂N/∂c = atan2(q, -c cσ) + c cσ q / (sin²ω sin²σ)."""
    cs, q, s2 = _band_parts(c, ss)
    return jnp.arctan2(q, -c * cs) + c * cs * q / (_nonzero(s2) * ss**2)


@jax.custom_jvp
def _band_ds(c, ss):
    """∂N/∂sσ = 2 (z - atan z) / sin³σ, z = q/cσ (set to 0 at σ = π/2, where it is +∞)."""
    cs, q, _ = _band_parts(c, ss)
    small = q < 0.5 * cs
    z = q / jnp.where(small, cs, 1.0)
    near = -2.0 * _atan_minus_id(jnp.where(small, z, 0.0))
    far = 2.0 * (q / _nonzero(cs) - jnp.arctan2(q, cs))
    return jnp.where(cs > 0, jnp.where(small, near, far), 0.0) / ss**3


def _band_hessian(c, ss):
    """(N_cc, N_cs, N_ss) = (2 cσ q/(s⁴ sσ²), -2 c q/(sσ³ cσ s²), -6(z - atan z)/sσ⁴ + 2q/(sσ² cσ³))."""
    cs, q, s2 = _band_parts(c, ss)
    s2 = _nonzero(s2)
    ok = cs > 0
    csn = _nonzero(cs)
    n_cc = 2.0 * cs * q / (s2 * s2 * ss**2)
    n_cs = jnp.where(ok, -2.0 * c * q / (ss**3 * csn * s2), 0.0)
    n_ss = jnp.where(ok, -3.0 * _band_ds(c, ss) / ss + 2.0 * q / (ss**2 * csn**3), 0.0)
    return n_cc, n_cs, n_ss


@_band.defjvp
def _band_jvp(primals, tangents):
    (c, ss), (dc, dss) = primals, tangents
    return _band(c, ss), _band_dc(c, ss) * dc + _band_ds(c, ss) * dss


@_band_dc.defjvp
def _band_dc_jvp(primals, tangents):
    (c, ss), (dc, dss) = primals, tangents
    n_cc, n_cs, _ = _band_hessian(c, ss)
    return _band_dc(c, ss), n_cc * dc + n_cs * dss


@_band_ds.defjvp
def _band_ds_jvp(primals, tangents):
    (c, ss), (dc, dss) = primals, tangents
    _, n_cs, n_ss = _band_hessian(c, ss)
    return _band_ds(c, ss), n_cs * dc + n_ss * dss


def sphere_cap_irradiance(cos_omega, sin_sigma):
    """Snyder's sub-hemispherical irradiance normalised by the cap size, I_sub(ω, σ) / sin²σ.

    I_sub is the cosine-weighted, horizon-clipped solid angle of a cap of angular radius σ whose
    centre is at angle ω from the normal, over π (DESIGN.md, four ω ranges):

    - cos ω ≥ sin σ (ω ≤ π/2 - σ, wholly above the horizon): cos ω
    - |cos ω| < sin σ (the band, straddling the horizon): Snyder's (π cos ω sin²σ + G - H)/π
      and (G + H)/π, evaluated in the equivalent well-conditioned form described in the module
    - cos ω ≤ -sin σ (ω ≥ π/2 + σ): 0

    So it tends to max(cos ω, 0) as σ → 0 (the point light) and equals (1 + cos ω)/2 at
    σ = π/2 (a light filling the hemisphere).  ``cos_omega`` is clipped to [-1, 1] and
    ``sin_sigma`` to [0, 1].  Values and first and second derivatives are finite everywhere,
    also on the seams |cos ω| = sin σ (where the function is C², its second derivative → 0);
    the derivative in sin σ is +∞ at sin σ = 1 (the light touching the surface) and is
    returned as 0 there.
    """
    c = _clip_cos(cos_omega)
    ss = _clamp(sin_sigma, 0.0, 1.0)
    above = c >= ss
    band = (c < ss) & (c > -ss)
    value = _band(jnp.where(band, c, 0.0), jnp.where(band, ss, 0.5)) / jnp.pi
    return jnp.where(above, c, jnp.where(band, value, 0.0))


def small_cap_irradiance(cos_omega, sin_sigma):
    """The small-cap limit of :func:`sphere_cap_irradiance` (relative error O(σ²)).

    A cap of small angular radius σ near the horizon is a flat disc; with t = cos ω / sin σ
    (≈ δ/σ for the elevation δ = π/2 - ω) its cosine-weighted area over the disc's is
    ∫_{-t}^{1} (t + v) 2 sqrt(1 - v²) dv, so for |t| < 1

        I_sub / sin²σ ≈ (sin σ / π) · [t (π/2 + t sqrt(1 - t²) + asin t) + (2/3)(1 - t²)^{3/2}]

    (cos ω above the band, 0 below).  Written with sin σ and cos ω rather than σ and δ it joins
    the outer branches exactly (value and slope).  Not used by :class:`SphereLight`, whose
    band formula is accurate at small σ; kept as the independent check of that claim.
    """
    c = _clip_cos(cos_omega)
    ss = _clamp(sin_sigma, 0.0, 1.0)
    t = jnp.clip(c / _nonzero(ss), -1.0, 1.0)
    root = safe_sqrt((1.0 - t) * (1.0 + t))
    segment = jnp.pi / 2 + t * root + jnp.arcsin(t)
    disc = ss / jnp.pi * (t * segment + (2.0 / 3.0) * (1.0 - t * t) * root)
    return jnp.where(c >= ss, c, jnp.where(c > -ss, disc, 0.0))


class SphereLight(Light):
    """A spherical light of radius R (Snyder's sub-hemispherical closed form, DESIGN.md):

        E = I0 · f_spot(l) · I_sub(ω, σ) / (sin²σ · att(r)),   σ = asin(R/r),

    normalised so that R = 0 is exactly :class:`PointLight` (same ``intensity``,
    ``attenuation``, ``falloff``; f_spot is evaluated towards the centre).  With att = r² this
    is π L I_sub for a Lambertian sphere of radiance L = I0/(π R²).

    Points inside the light (r < R) are not physical; there r is clamped to R (σ = π/2, the
    light fills the hemisphere, E = I0 f (1 + cos ω)/2 / att(R)): the limit of contact, finite
    and continuous, with finite gradients (no ``error_if``, so a fit whose depth passes
    through the light keeps going).  ``radius`` < 0 raises ``ValueError``.
    """

    position: Float[Array, "... 3"]
    radius: Float[Array, "..."]
    intensity: Float[Array, "..."]
    attenuation: Float[Array, "... 3"]
    falloff: Falloff

    def __init__(self, position, radius, intensity=1.0, attenuation=(0.0, 0.0, 1.0), falloff=None):
        self.position = _f(position)
        self.radius = _f(radius)
        self.intensity = _f(intensity)
        self.attenuation = _f(attenuation)
        self.falloff = Isotropic() if falloff is None else falloff
        _require(self.radius >= 0, f"SphereLight radius must be >= 0 (0 = point light), got {_concrete(self.radius)}")
        _check_attenuation(self.attenuation)

    def _geometry(self, points):
        l, r = to_light(self.position, points)
        r = jnp.maximum(r, self.radius)  # points inside the light see it at contact
        sin_sigma = self.radius / _nonzero(r)
        return l, r, sin_sigma

    def specular_source(self, points):
        l, r, _ = self._geometry(points)
        return l, self.intensity * self.falloff(l) / attenuation(r, self.attenuation)

    def irradiance(self, points, normals):
        l, r, sin_sigma = self._geometry(points)
        e = self.intensity * self.falloff(l) / attenuation(r, self.attenuation)
        return e * sphere_cap_irradiance(dot(normals, l), sin_sigma)


# --------------------------------------------------------------------------- disc light


def rotate_z_to(axis, v):
    """Rodrigues' rotation taking ẑ to the unit ``axis`` S, applied to v (..., 3).

    R v = c v + u × v + u (u·v)/(1 + c) with u = ẑ × S, c = ẑ·S (the axis-angle form with the
    angle's sine and cosine folded in).  At S = -ẑ, where the rotation axis is undefined, the
    half-turn about x is used."""
    c = axis[..., 2]
    u = jnp.stack([-axis[..., 1], axis[..., 0], jnp.zeros_like(c)], -1)
    ok = 1.0 + c > 1e-6
    inv = jnp.where(ok, 1.0 / jnp.where(ok, 1.0 + c, 1.0), 0.0)
    turned = c[..., None] * v + jnp.cross(u, v) + u * (dot(u, v, keepdims=True) * inv[..., None])
    flipped = v * jnp.array([1.0, -1.0, -1.0], v.dtype)
    return jnp.where(ok[..., None], turned, flipped)


def disc_samples(rings: int, segments: int):
    """Quadrature on the unit disc: points (J, 3) in the xy-plane and weights (J,) summing to 1.

    Gauss–Legendre in u = ρ² (the ring average of a smooth function is smooth in ρ²) times
    the uniform rule in θ, so each weight is the sample's share of the disc's area."""
    x, w = np.polynomial.legendre.leggauss(rings)
    u, wu = (x + 1) / 2, w / 2  # on [0, 1], weights sum to 1
    rho = np.sqrt(u)
    theta = 2 * np.pi * (np.arange(segments) + 0.5) / segments
    pts = np.stack([np.outer(rho, np.cos(theta)), np.outer(rho, np.sin(theta)), np.zeros((rings, segments))], -1)
    wts = np.outer(wu, np.full(segments, 1.0 / segments))
    return pts.reshape(-1, 3), wts.reshape(-1)


class DiscLight(Light):
    """A flat Lambertian disc of radius R at P facing S, by ring quadrature (DESIGN.md):

        E = I0 Σ_j w_j · max(-l_j·S, 0) · max(n·l_j, 0) / r_j²,

    each sample Q_j = P + R·Rot(ẑ→S)(ρ_j cos θ_j, ρ_j sin θ_j, 0) a point light weighted by its
    share w_j of the disc's area (Σ w_j = 1) and by the emitter cosine; l_j, r_j point from X
    to Q_j.  Normalisation: ``intensity`` I0 is the radiant intensity along the axis, so in the
    far field (R/r → 0) E → I0 max(-l·S, 0) max(n·l, 0)/r², a point light with the emitter
    cosine as its falloff; the radiance is L = I0/(π R²) (on the axis at distance d, facing
    the disc, E = I0/(R² + d²) exactly).  ``rings`` Gauss–Legendre nodes in ρ² times
    ``segments`` azimuths (see :func:`disc_samples`); the frame Rot(ẑ→S) is singular only at
    S = -ẑ (a disc facing the camera), where the azimuths jump by the quadrature error.
    """

    position: Float[Array, "... 3"]
    axis: Float[Array, "... 3"]
    radius: Float[Array, "..."]
    intensity: Float[Array, "..."]
    rings: int = eqx.field(static=True, default=8)
    segments: int = eqx.field(static=True, default=16)

    def __init__(self, position, axis, radius, intensity=1.0, rings=8, segments=16):
        self.position = _f(position)
        self.axis = safe_normalize(_f(axis))
        self.radius = _f(radius)
        self.intensity = _f(intensity)
        if int(rings) != rings or rings < 1 or int(segments) != segments or segments < 1:
            raise ValueError(f"DiscLight rings and segments must be positive integers, got {rings}, {segments}")
        self.rings, self.segments = int(rings), int(segments)
        _require(safe_norm(_f(axis)) > 0, "DiscLight axis must be a non-zero vector")
        _require(self.radius >= 0, f"DiscLight radius must be >= 0, got {_concrete(self.radius)}")

    def sample_points(self):
        """Sample positions (J, 3) and area weights (J,)."""
        pts, wts = disc_samples(self.rings, self.segments)
        axis = safe_normalize(self.axis)
        q = self.position + self.radius * rotate_z_to(axis, jnp.asarray(pts, self.axis.dtype))
        return q, jnp.asarray(wts, self.axis.dtype)

    def specular_source(self, points):
        l, r = to_light(self.position, points)
        emit = jnp.maximum(-dot(l, safe_normalize(self.axis)), 0.0)
        return l, self.intensity * emit / jnp.maximum(r * r, eps_for(r))

    def irradiance(self, points, normals):
        q, w = self.sample_points()
        axis = safe_normalize(self.axis)
        l, r = to_light(q, points[..., None, :])  # (..., J, 3), (..., J)
        emit = jnp.maximum(-dot(l, axis), 0.0)
        cos_n = jnp.maximum(dot(normals[..., None, :], l), 0.0)
        return self.intensity * jnp.sum(w * emit * cos_n / jnp.maximum(r * r, eps_for(r)), -1)


# --------------------------------------------------------------------------- polygon light


def _edge_term(a, b, n):
    """Θ (Γ·n) for one edge seen from X: a, b = V_i - X, V_{i+1} - X; Γ = unit (b × a).

    Θ Γ = atan2(|b×a|, a·b) (b×a)/|b×a|, with atan(x)/x by its series at small angles and zero
    for a degenerate edge (a or b = 0), so values and gradients stay finite."""
    cr = jnp.cross(b, a)
    s2 = dot(cr, cr)
    d = dot(a, b)
    ncr = dot(n, cr)
    tiny = eps_for(a)
    small = (d > 0) & (s2 < 1e-6 * d * d)  # angle below 1e-3
    ds = jnp.where(small, d, 1.0)
    x2 = s2 / (ds * ds)
    series = ncr / ds * (1.0 - x2 / 3.0 + x2 * x2 / 5.0)
    degenerate = (s2 <= tiny * tiny) & ~small
    s = safe_sqrt(jnp.where(small | degenerate, 1.0, s2))
    exact = ncr * jnp.arctan2(s, jnp.where(small | degenerate, 1.0, d)) / s
    return jnp.where(small, series, jnp.where(degenerate, 0.0, exact))


def lambert_polygon(vertices, points, normals):
    """Lambert's formula for a convex polygon clipped to the horizon of X (DESIGN.md):

        I_poly = (1/2π) Σ_i Θ_i (Γ_i · n),

    Θ_i the angle between V_i - X and V_{i+1} - X, Γ_i the unit normal of (V_{i+1}-X) × (V_i-X).
    Sign convention: positive when X sees the vertices counter-clockwise, i.e. when X is on the
    side the right-hand normal (V_2 - V_1) × (V_3 - V_1) points to; negative from behind.

    Clipping (Sutherland–Hodgman against the plane n·(V - X) = 0, keeping n·(V - X) ≥ 0): edge
    i keeps its parameter interval where it is above the plane, [0, 1], [0, t*] or [t*, 1]
    with t* = d_i/(d_i - d_{i+1}) (an empty edge collapses to a point), and one horizon edge
    joins the exit point to the entry point: M + 1 edges, a fixed count, so it jits.  The
    kept part moves continuously as a vertex crosses the plane, so it is differentiable and
    exact when a vertex lies on it.  ``vertices`` (M, 3); returns (...,).
    """
    v = vertices
    rel = v - points[..., None, :]  # (..., M, 3)
    nxt = jnp.roll(rel, -1, axis=-2)
    d0 = dot(rel, normals[..., None, :])
    d1 = jnp.roll(d0, -1, axis=-1)
    in0, in1 = d0 >= 0, d1 >= 0
    exits, enters = in0 & ~in1, ~in0 & in1
    cross = exits | enters
    t = d0 / jnp.where(cross, d0 - d1, 1.0)
    t = jnp.where(cross, t, 0.0)
    t_start = jnp.where(in0, 0.0, jnp.where(enters, t, 0.0))
    t_end = jnp.where(in1, 1.0, jnp.where(exits, t, 0.0))
    a = rel + t_start[..., None] * (nxt - rel)
    b = rel + t_end[..., None] * (nxt - rel)
    n = normals[..., None, :]
    total = jnp.sum(_edge_term(a, b, n), -1)
    hit = rel + t[..., None] * (nxt - rel)
    exit_pt = jnp.sum(jnp.where(exits[..., None], hit, 0.0), -2)
    entry_pt = jnp.sum(jnp.where(enters[..., None], hit, 0.0), -2)
    total = total + _edge_term(exit_pt, entry_pt, normals)
    return total / (2 * jnp.pi)


def polygon_area_normal(vertices):
    """Newell's vector Σ V_i × V_{i+1} / 2: the area times the unit right-hand normal."""
    return 0.5 * jnp.sum(jnp.cross(vertices, jnp.roll(vertices, -1, axis=-2)), -2)


class PolygonLight(Light):
    """A planar convex polygon emitting uniform radiance L from its front (DESIGN.md,
    Lambert's formula): E = π L max(I_poly, 0), see :func:`lambert_polygon`.

    ``vertices`` (M, 3), M ≥ 3, counter-clockwise seen from the lit side (the right-hand normal
    (V_2 - V_1) × (V_3 - V_1) is the emission direction); points behind it get 0.
    ``specular_source`` points to the centroid with the far-field factor
    E' = L A max(-l·N, 0)/r² (A the area, N the unit emission normal): a point light of
    intensity L·A with the emitter cosine.
    """

    vertices: Float[Array, "... m 3"]
    radiance: Float[Array, "..."]

    def __init__(self, vertices, radiance=1.0):
        self.vertices = _f(vertices)
        self.radiance = _f(radiance)
        if self.vertices.ndim != 2 or self.vertices.shape[-1] != 3 or self.vertices.shape[0] < 3:
            raise ValueError(f"PolygonLight vertices must have shape (M, 3) with M >= 3, got {self.vertices.shape}")
        _require(safe_norm(polygon_area_normal(self.vertices)) > 0, "PolygonLight vertices span no area (collinear or repeated)")

    def irradiance(self, points, normals):
        return jnp.pi * self.radiance * jnp.maximum(lambert_polygon(self.vertices, points, normals), 0.0)

    def specular_source(self, points):
        an = polygon_area_normal(self.vertices)
        centroid = jnp.mean(self.vertices, -2)
        l, r = to_light(centroid, points)
        emit = jnp.maximum(-dot(l, safe_normalize(an)), 0.0)
        return l, self.radiance * safe_norm(an) * emit / jnp.maximum(r * r, eps_for(r))


def area_point_limit(lights):
    """The point light a flat area light becomes far away (R/r → 0): at the disc's centre
    (the polygon's centroid) with the emitter's cosine as its falloff (a power falloff of
    exponent 1 about the emission normal) and the radiant intensity along it — I0 for a disc,
    L·A for a polygon of area A.  What both lights' ``specular_source`` already uses."""
    if isinstance(lights, DiscLight):
        position, axis, intensity = lights.position, lights.axis, lights.intensity
    elif isinstance(lights, PolygonLight):
        an = polygon_area_normal(lights.vertices)
        position, axis = jnp.mean(lights.vertices, -2), safe_normalize(an)
        intensity = lights.radiance * safe_norm(an)
    else:
        raise TypeError(f"area_point_limit takes disc or polygon lights, not {type(lights).__name__}")
    ones = jnp.ones(jnp.shape(intensity), jnp.result_type(intensity))
    falloff = PowerFalloff(axis, ones, -ones, 0.02 * ones)
    return PointLight(position, intensity, jnp.broadcast_to(jnp.asarray([0.0, 0.0, 1.0], ones.dtype), jnp.shape(position)),
                      falloff)


# --------------------------------------------------------------------------- hemisphere light


def hemisphere_constant(cos_omega):
    """E/(π L) of a uniform sky hemisphere at angle ω from its zenith: (1 + cos ω)/2."""
    return 0.5 * (1.0 + _clip_cos(cos_omega))


@jax.custom_jvp
def _hemisphere_cosine(c):
    s = safe_sqrt((1.0 - c) * (1.0 + c))
    omega = safe_acos(c)
    return 2.0 / (3.0 * jnp.pi) * (s**3 + c * (jnp.pi - omega + s * c))


@_hemisphere_cosine.defjvp
def _hemisphere_cosine_jvp(primals, tangents):
    (c,), (dc,) = primals, tangents
    return _hemisphere_cosine(c), 2.0 / (3.0 * jnp.pi) * (jnp.pi - safe_acos(c)) * dc


def hemisphere_cosine(cos_omega):
    """E/(π L_z) of a sky whose radiance is L_z cos θ (θ from the zenith):
    (2/3π)(sin³ω + cos ω (π - ω + sin ω cos ω)); 2/3 facing the zenith, 0 facing the nadir.

    Its derivative in cos ω is (2/3π)(π - ω) in closed form (a custom JVP), so the slope is
    exact at ω = 0 and π too."""
    return _hemisphere_cosine(_clip_cos(cos_omega))


HEMISPHERE_WEIGHTINGS = {"constant": 0.0, "cosine": 1.0, "mix": 2.0 / 3.0}


class HemisphereLight(Light):
    """Sky light over the hemisphere around ``up`` (DESIGN.md): the sky radiance at angle θ from
    the zenith is L_z ((1 - m) + m cos θ), so

        E = I · [(1 - m) (1 + n·L)/2 + m (2/3π)(sin³ω + cos ω (π - ω + sin ω cos ω))],

    with ``intensity`` I = π L_z, ω the angle between n and ``up`` L.  ``weighting``:
    ``'constant'`` (m = 0), ``'cosine'`` (m = 1) or ``'mix'`` with ``mix`` m ∈ [0, 1] (default
    2/3: L ∝ 1 + 2 cos θ, the CIE overcast sky).  No direction for highlights: E' = 0.
    """

    up: Float[Array, "... 3"]
    intensity: Float[Array, "..."]
    mix: Float[Array, "..."]
    weighting: str = eqx.field(static=True, default="mix")

    def __init__(self, up=(0.0, -1.0, 0.0), intensity=1.0, mix=None, weighting="mix"):
        if weighting not in HEMISPHERE_WEIGHTINGS:
            raise ValueError(f"HemisphereLight weighting must be one of {tuple(HEMISPHERE_WEIGHTINGS)}, got {weighting!r}")
        if mix is not None and weighting != "mix":
            raise ValueError(f"HemisphereLight mix is only used with weighting='mix' (got weighting={weighting!r})")
        self.up = safe_normalize(_f(up))
        self.intensity = _f(intensity)
        self.mix = _f(HEMISPHERE_WEIGHTINGS[weighting] if mix is None else mix)
        self.weighting = weighting
        _require(safe_norm(_f(up)) > 0, "HemisphereLight up must be a non-zero vector")
        _require((self.mix >= 0) & (self.mix <= 1), f"HemisphereLight mix must be in [0, 1], got {_concrete(self.mix)}")

    def irradiance(self, points, normals):
        c = dot(normals, safe_normalize(self.up))
        c = jnp.broadcast_to(c, points.shape[:-1])
        return self.intensity * ((1.0 - self.mix) * hemisphere_constant(c) + self.mix * hemisphere_cosine(c))

    def specular_source(self, points):
        l = jnp.broadcast_to(safe_normalize(self.up), points.shape)
        return l, jnp.zeros(points.shape[:-1], points.dtype)


# --------------------------------------------------------------------------- spherical harmonics

#: Â_l of the clamped cosine max(cos θ, 0) per coefficient (l = 0, 1, 1, 1, 2, ...):
#: π, 2π/3, π/4 (Ramamoorthi & Hanrahan 2001).
SH_CLAMPED_COSINE = (np.pi,) + (2 * np.pi / 3,) * 3 + (np.pi / 4,) * 5
_SH_L = (0, 1, 1, 1, 2, 2, 2, 2, 2)


def sh_basis(d):
    """The 9 real spherical harmonics Y_lm of order ≤ 2 at directions d (..., 3) → (..., 9),
    ordered (0,0), (1,-1), (1,0), (1,1), (2,-2), (2,-1), (2,0), (2,1), (2,2), in the camera frame:
    0.282095; 0.488603 (y, z, x); 1.092548 (xy, yz), 0.315392 (3z² - 1), 1.092548 xz,
    0.546274 (x² - y²)."""
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    c0, c1 = 0.5 / math.sqrt(math.pi), math.sqrt(3 / (4 * math.pi))
    c2, c20, c22 = 0.5 * math.sqrt(15 / math.pi), 0.25 * math.sqrt(5 / math.pi), 0.25 * math.sqrt(15 / math.pi)
    return jnp.stack(
        [jnp.full_like(x, c0), c1 * y, c1 * z, c1 * x, c2 * x * y, c2 * y * z, c20 * (3 * z * z - 1), c2 * x * z, c22 * (x * x - y * y)],
        -1,
    )


def sh_irradiance(coeffs, normals):
    """E(n) = Σ_lm Â_l L_lm Y_lm(n) (Ramamoorthi & Hanrahan 2001) for radiance coefficients
    ``coeffs`` (9,) → (...,) or (9, C) → (..., C)."""
    a = jnp.asarray(SH_CLAMPED_COSINE, coeffs.dtype)
    y = sh_basis(normals) * a
    return jnp.tensordot(y, coeffs, axes=([-1], [0]))


def sh_project_cap(direction, sigma, radiance=1.0):
    """Radiance coefficients L_lm (9,) (or (9, C) for radiance (C,)) of a uniform cap of
    radiance L and angular radius σ around ``direction`` (zonal harmonics):

        L_lm = 2π L g_l Y_lm(d),  g_0 = 1 - cos σ,  g_1 = sin²σ/2,  g_2 = cos σ sin²σ/2,

    g_l = ∫_{cos σ}^{1} P_l(t) dt.  Its exact irradiance is π L sin²σ ·
    :func:`sphere_cap_irradiance`; the order-2 irradiance differs by the truncated l ≥ 3 terms.
    """
    d = safe_normalize(_f(direction))
    sigma = _f(sigma)
    radiance = _f(radiance)
    cs, ss2 = jnp.cos(sigma), jnp.sin(sigma) ** 2
    g = jnp.stack([2 * jnp.sin(sigma / 2) ** 2, ss2 / 2, cs * ss2 / 2])
    gl = g[jnp.asarray(_SH_L)]
    out = 2 * jnp.pi * gl * sh_basis(d)
    return out.reshape(out.shape + (1,) * radiance.ndim) * radiance


class SHLight(Light):
    """Distant lighting by order-2 spherical harmonics (9 coefficients, DESIGN.md):
    E(n) = Σ Â_l L_lm Y_lm(n) with Â = (π, 2π/3, π/4), see :func:`sh_irradiance`; ``coeffs``
    (9,) grey or (9, C) per channel (the irradiance is then (..., C)), camera-frame directions.
    A smooth model of unknown natural light; it has no direction for highlights: E' = 0.
    """

    coeffs: Float[Array, "... 9"]

    def __init__(self, coeffs):
        self.coeffs = _f(coeffs)
        if self.coeffs.ndim not in (1, 2) or self.coeffs.shape[0] != 9:
            raise ValueError(f"SHLight coeffs must have shape (9,) or (9, C), got {self.coeffs.shape}")

    def irradiance(self, points, normals):
        e = sh_irradiance(self.coeffs, normals)
        return jnp.broadcast_to(e, points.shape[:-1] + self.coeffs.shape[1:])

    def specular_source(self, points):
        l = jnp.zeros(points.shape, points.dtype)
        return l, jnp.zeros(points.shape[:-1], points.dtype)
