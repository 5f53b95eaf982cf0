"""Light models (docs/model.md, "Lights"), all in the camera frame.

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

One module per concept: :mod:`.base` (the :class:`Light` base, attenuation, stacking),
:mod:`.falloff`, :mod:`.point`, :mod:`.sphere`, :mod:`.area` (disc, polygon) and
:mod:`.environment` (hemisphere, spherical harmonics).
"""

from .area import (
    DiscLight,
    PolygonLight,
    area_point_limit,
    lambert_polygon,
    rotate_z_to,
)
from .base import Light, attenuation, num_lights, stack, to_light
from .environment import (
    SH_CLAMPED_COSINE,
    HemisphereLight,
    SHLight,
    hemisphere_constant,
    hemisphere_cosine,
    sh_basis,
    sh_irradiance,
    sh_project_cap,
)
from .falloff import BeamFalloff, Falloff, Isotropic, PowerFalloff
from .point import DirectionalLight, PointLight
from .sphere import SphereLight, small_cap_irradiance, sphere_cap_irradiance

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
    "rotate_z_to",
    "to_light",
]
