"""Distant lighting without a direction: the hemisphere and order-2 spherical harmonics
(docs/model.md, "Lights")."""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ...errors import InputError
from .._math import dot, safe_acos, safe_norm, safe_normalize, safe_sqrt
from .base import Light, as_float, clip_cos, concrete, require

# --------------------------------------------------------------------------- hemisphere light


def hemisphere_constant(cos_omega):
    """E/(π L) of a uniform sky hemisphere at angle ω from its zenith: (1 + cos ω)/2."""
    return 0.5 * (1.0 + clip_cos(cos_omega))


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
    return _hemisphere_cosine(clip_cos(cos_omega))


HEMISPHERE_WEIGHTINGS = {"constant": 0.0, "cosine": 1.0, "mix": 2.0 / 3.0}


class HemisphereLight(Light):
    """Sky light over the hemisphere around ``up`` (docs/model.md, Lights: hemisphere lights):
    the sky radiance at angle θ from the zenith is L_z ((1 - m) + m cos θ), so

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
            raise InputError(
                f"HemisphereLight weighting must be one of {tuple(HEMISPHERE_WEIGHTINGS)}, got {weighting!r}"
            )
        if mix is not None and weighting != "mix":
            raise InputError(f"HemisphereLight mix is only used with weighting='mix' (got weighting={weighting!r})")
        self.up = safe_normalize(as_float(up))
        self.intensity = as_float(intensity)
        self.mix = as_float(HEMISPHERE_WEIGHTINGS[weighting] if mix is None else mix)
        self.weighting = weighting
        require(safe_norm(as_float(up)) > 0, "HemisphereLight up must be a non-zero vector")
        require((self.mix >= 0) & (self.mix <= 1), f"HemisphereLight mix must be in [0, 1], got {concrete(self.mix)}")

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
        [
            jnp.full_like(x, c0),
            c1 * y,
            c1 * z,
            c1 * x,
            c2 * x * y,
            c2 * y * z,
            c20 * (3 * z * z - 1),
            c2 * x * z,
            c22 * (x * x - y * y),
        ],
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
    d = safe_normalize(as_float(direction))
    sigma = as_float(sigma)
    radiance = as_float(radiance)
    cs, ss2 = jnp.cos(sigma), jnp.sin(sigma) ** 2
    g = jnp.stack([2 * jnp.sin(sigma / 2) ** 2, ss2 / 2, cs * ss2 / 2])
    gl = g[jnp.asarray(_SH_L)]
    out = 2 * jnp.pi * gl * sh_basis(d)
    return out.reshape(out.shape + (1,) * radiance.ndim) * radiance


class SHLight(Light):
    """Distant lighting by order-2 spherical harmonics (9 coefficients; docs/model.md, Lights:
    spherical-harmonic lighting):
    E(n) = Σ Â_l L_lm Y_lm(n) with Â = (π, 2π/3, π/4), see :func:`sh_irradiance`; ``coeffs``
    (9,) grey or (9, C) per channel (the irradiance is then (..., C)), camera-frame directions.
    A smooth model of unknown natural light; it has no direction for highlights: E' = 0.
    """

    coeffs: Float[Array, "... 9"]

    def __init__(self, coeffs):
        self.coeffs = as_float(coeffs)
        if self.coeffs.ndim not in (1, 2) or self.coeffs.shape[0] != 9:
            raise InputError(f"SHLight coeffs must have shape (9,) or (9, C), got {self.coeffs.shape}")

    def irradiance(self, points, normals):
        e = sh_irradiance(self.coeffs, normals)
        return jnp.broadcast_to(e, points.shape[:-1] + self.coeffs.shape[1:])

    def specular_source(self, points):
        l = jnp.zeros(points.shape, points.dtype)
        return l, jnp.zeros(points.shape[:-1], points.dtype)
