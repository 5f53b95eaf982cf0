"""The light model a fit uses, made from the lights a capture came with, and its name."""

from __future__ import annotations

import jax.numpy as jnp

from ..model import lights as L
from ..scene import DataError

__all__ = ["light_model_name", "model_lights"]


def model_lights(lights, kind: str, radius_init: float = 0.1):
    """The light model to fit, made from the lights the data came with.

    ``data`` keeps them; ``point`` turns sphere lights into point lights at their centres (the
    R = 0 member of the family); ``sphere`` turns point lights into sphere lights of radius
    ``radius_init`` (a starting value, fitted when ``light_radius`` is free)."""
    same = {"directional": L.DirectionalLight, "sphere": L.SphereLight, "disc": L.DiscLight, "polygon": L.PolygonLight}
    if kind in ("data", "auto") or (kind in same and isinstance(lights, same[kind])):
        return lights
    if kind == "point":
        if isinstance(lights, L.SphereLight):
            return L.PointLight(lights.position, lights.intensity, lights.attenuation, lights.falloff)
        if isinstance(lights, L.PointLight):
            return lights
    if kind == "spot":
        if isinstance(lights, L.PointLight) and not isinstance(lights.falloff, L.Isotropic):
            return lights
    if kind == "sphere":
        if isinstance(lights, L.SphereLight):
            return lights
        if isinstance(lights, L.PointLight):
            k = lights.intensity.shape[0]
            r = jnp.full((k,), radius_init, lights.intensity.dtype)
            return L.SphereLight(lights.position, r, lights.intensity, lights.attenuation, lights.falloff)
    if kind == "directional" and isinstance(lights, L.DirectionalLight):
        return lights
    raise DataError(
        f"model.light = {kind!r} cannot be made from the data's {type(lights).__name__}s; "
        f"use model.light: data, or a light file with {kind} lights"
    )


def light_model_name(lights) -> str:
    """The light model's name as the config spells it: a point light with an emission profile
    (a :class:`~sfs_jax.model.lights.PowerFalloff` lobe or a :class:`~sfs_jax.model.lights.BeamFalloff`
    beam, e.g. Mitsuba's spot emitters) is ``spot``, as :func:`model_lights` reads it."""
    name = type(lights).__name__.replace("Light", "").lower()
    if name == "point" and not isinstance(lights.falloff, L.Isotropic):
        return "spot"
    return name
