"""The names of the fit's free variables, without JAX: :mod:`sfs_jax.energy` defines the
variables under these names, and :mod:`sfs_jax.config` checks a stage's ``free`` list against
them without loading the model."""

from __future__ import annotations

__all__ = ["PIXEL_FIELDS", "GLOBAL_VARS", "ALL_VARS"]

#: variables that live on the pixel grid (handled by the structured step)
PIXEL_FIELDS = ("depth", "albedo", "specular")
#: variables shared by all pixels (lights and global material)
GLOBAL_VARS = (
    "shininess",
    "ambient",
    "gain",
    "light_intensity",
    "light_position",
    "light_axis",
    "light_exponent",
    "light_radius",
)
ALL_VARS = PIXEL_FIELDS + GLOBAL_VARS
