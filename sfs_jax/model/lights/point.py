"""Directional and point lights (docs/model.md, "Lights")."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from .._math import dot, safe_normalize
from .base import Light, as_float, attenuation, check_attenuation, to_light
from .falloff import Falloff, Isotropic


class DirectionalLight(Light):
    """E = E0 · max(n·l, 0) with a fixed unit direction l (towards the light)."""

    direction: Float[Array, "... 3"]
    intensity: Float[Array, "..."]

    def __init__(self, direction, intensity=1.0):
        self.direction = safe_normalize(as_float(direction))
        self.intensity = as_float(intensity)

    def irradiance(self, points, normals):
        return self.intensity * jnp.maximum(dot(normals, self.direction), 0.0)

    def specular_source(self, points):
        l = jnp.broadcast_to(self.direction, points.shape)
        return l, jnp.broadcast_to(self.intensity, points.shape[:-1])


class PointLight(Light):
    """E = I0 · f_spot(l) · max(n·l, 0) / att(r)  (docs/model.md, Lights: point lights)."""

    position: Float[Array, "... 3"]
    intensity: Float[Array, "..."]
    attenuation: Float[Array, "... 3"]
    falloff: Falloff

    def __init__(self, position, intensity=1.0, attenuation=(0.0, 0.0, 1.0), falloff=None):
        self.position = as_float(position)
        self.intensity = as_float(intensity)
        self.attenuation = as_float(attenuation)
        self.falloff = Isotropic() if falloff is None else falloff
        check_attenuation(self.attenuation)

    def specular_source(self, points):
        l, r = to_light(self.position, points)
        return l, self.intensity * self.falloff(l) / attenuation(r, self.attenuation)

    def irradiance(self, points, normals):
        l, e = self.specular_source(points)
        return e * jnp.maximum(dot(normals, l), 0.0)
