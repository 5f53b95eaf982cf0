"""The spherical ("sub-hemispherical") area light: Snyder's closed form of a uniform sphere's
irradiance on a tilted surface element (docs/model.md, "Lights")."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._math import dot, safe_sqrt
from .base import Light, as_float, attenuation, check_attenuation, clamp, clip_cos, concrete, require, to_light
from .falloff import Falloff, Isotropic

# --------------------------------------------------------------------------- sphere light
#
# Snyder's band formula (docs/model.md, Lights: sphere lights), rewritten without its
# ill-conditioned pieces.  With c = cos ω, s = sin ω, sσ = sin σ, cσ = cos σ and q = sqrt(sin²σ - cos²ω) (> 0 inside the band
# |c| < sσ), Snyder's γ = asin(cσ/s) has cos γ = q/s, sin γ = cσ/s, and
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
    centre is at angle ω from the normal, over π (Snyder's four ω ranges; docs/model.md,
    Lights: sphere lights):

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
    c = clip_cos(cos_omega)
    ss = clamp(sin_sigma, 0.0, 1.0)
    above = c >= ss
    # below sin σ = 1e-9 (float32; 1e-60 in float64) the band is left to the outer branches (0
    # there, off by less than sin σ): its derivatives divide by sin⁴σ, which underflows below
    # that (NaN in float32 at sin σ = 1e-38 on the horizon, cos ω = 0)
    ss_min = 1e-60 if jnp.result_type(ss) == jnp.float64 else 1e-9
    band = (c < ss) & (c > -ss) & (ss > ss_min)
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
    c = clip_cos(cos_omega)
    ss = clamp(sin_sigma, 0.0, 1.0)
    t = jnp.clip(c / _nonzero(ss), -1.0, 1.0)
    root = safe_sqrt((1.0 - t) * (1.0 + t))
    segment = jnp.pi / 2 + t * root + jnp.arcsin(t)
    disc = ss / jnp.pi * (t * segment + (2.0 / 3.0) * (1.0 - t * t) * root)
    return jnp.where(c >= ss, c, jnp.where(c > -ss, disc, 0.0))


class SphereLight(Light):
    """A spherical light of radius R (Snyder's sub-hemispherical closed form; docs/model.md,
    Lights: sphere lights):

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
        self.position = as_float(position)
        self.radius = as_float(radius)
        self.intensity = as_float(intensity)
        self.attenuation = as_float(attenuation)
        self.falloff = Isotropic() if falloff is None else falloff
        require(self.radius >= 0, f"SphereLight radius must be >= 0 (0 = point light), got {concrete(self.radius)}")
        check_attenuation(self.attenuation)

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
