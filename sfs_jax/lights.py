"""Light models (DESIGN.md, "Lights"), all in the camera frame.

Each light is a small :class:`equinox.Module` pytree with two methods shared by all lights:

``irradiance(points, normals)``
    E at surface points X (..., 3) with unit normals n (..., 3): shape (...,).
``specular_source(points)``
    ``(l, e)``: the unit direction towards the light (..., 3) and its unshadowed intensity
    factor E' = I0 · f_spot / att(r) (...,), used by the specular lobes and by cast shadows.
    Distant lighting without a direction (hemisphere, spherical harmonics) returns e = 0.

A rig of K lights of one kind is one module whose array leaves carry a leading axis K; the
renderer maps over it with :func:`jax.vmap` (see :func:`stack`).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._math import dot, safe_acos, safe_norm, safe_normalize, safe_pow, smoothstep

__all__ = [
    "Light",
    "Falloff",
    "Isotropic",
    "PowerFalloff",
    "BeamFalloff",
    "DirectionalLight",
    "PointLight",
    "attenuation",
    "stack",
    "num_lights",
]


def _f(x):
    return jnp.asarray(x, dtype=jnp.result_type(float))


# --------------------------------------------------------------------------- helpers


def attenuation(r, coeffs):
    """att(r) = a + b·r + c·r² with ``coeffs = (a, b, c)``; (0, 0, 1) is the physical r²."""
    a, b, c = coeffs[..., 0], coeffs[..., 1], coeffs[..., 2]
    return a + b * r + c * r * r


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

    ``axis`` S (unit, normalised on construction), ``exponent`` e ≥ 0.  The optional cutoff
    cos β fades f to zero as -l·S drops below ``cos_cutoff`` over a band of width ``softness``
    in cos θ (a smoothstep, so gradients exist).  ``cos_cutoff = -1`` disables it.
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

    def __call__(self, l):
        c = -dot(l, self.axis)
        lobe = safe_pow(c, self.exponent)
        cut = smoothstep(self.cos_cutoff, self.cos_cutoff + self.softness, c)
        return lobe * jnp.where(self.cos_cutoff <= -1.0, 1.0, cut)


class BeamFalloff(Falloff):
    """The theatrical spot profile of Mitsuba (``profile='mitsuba'``: linear in θ) and pbrt
    (``'pbrt'``: smoothstep in cos θ): 1 for θ ≤ beam, 0 for θ ≥ cutoff, θ the angle between
    the axis S and -l.  Mitsuba's corners are rounded over ``corner`` radians (a C1 blend) so
    the profile has gradients everywhere.  Angles in radians.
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
        self.corner = _f(0.05 * (cutoff - beam) if corner is None else corner)
        self.profile = profile

    def __call__(self, l):
        c = -dot(l, self.axis)
        if self.profile == "pbrt":
            return smoothstep(jnp.cos(self.cutoff), jnp.cos(self.beam), c)
        theta = safe_acos(c)
        t = (self.cutoff - theta) / (self.cutoff - self.beam)  # 1 at beam, 0 at cutoff
        w = self.corner / (self.cutoff - self.beam)
        return _soft_clip01(t, w)


def _soft_clip01(t, w):
    """clip(t, 0, 1) with both corners replaced by quadratic blends of half-width w (C1)."""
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

    def specular_source(self, points):
        l, r = to_light(self.position, points)
        return l, self.intensity * self.falloff(l) / attenuation(r, self.attenuation)

    def irradiance(self, points, normals):
        l, e = self.specular_source(points)
        return e * jnp.maximum(dot(normals, l), 0.0)
