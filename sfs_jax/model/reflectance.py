"""Reflectance (docs/model.md, Reflectance): Lambert albedo, Blinn–Phong and Phong lobes,
ambient and emission, per-image gain.

    Î_k = g_k · (b + k_e + a · E_k + s · lobe_k · E'_k)
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..errors import InputError
from ._math import dot, safe_normalize, safe_pow

__all__ = ["Material", "blinn_phong_lobe", "phong_lobe", "shade_pixel", "LOBES"]

LOBES = ("none", "blinn_phong", "phong")


def _f(x):
    return jnp.asarray(x, dtype=jnp.result_type(float))


def blinn_phong_lobe(normals, l, v, shininess):
    """(n·h)_+^α with the half vector h = (l + v)/|l + v| (zero when l = -v)."""
    h = safe_normalize(l + v)
    return safe_pow(dot(normals, h), shininess)


def phong_lobe(normals, l, v, shininess):
    """(r·v)_+^α with the mirror direction r = 2(n·l)n - l."""
    r = 2.0 * dot(normals, l, keepdims=True) * normals - l
    return safe_pow(dot(r, v), shininess)


class Material(eqx.Module):
    """Surface reflectance. ``albedo`` (H, W) grey or (H, W, C) colour (or a scalar);
    ``specular`` s per pixel or global; ``shininess`` α; ``ambient`` b and ``emission`` k_e
    (scalars or per channel).  ``lobe`` is ``'none'`` (Lambert), ``'blinn_phong'`` or ``'phong'``."""

    albedo: Float[Array, "..."]
    specular: Float[Array, "..."] = 0.0
    shininess: Float[Array, ""] = 1.0
    ambient: Float[Array, "..."] = 0.0
    emission: Float[Array, "..."] = 0.0
    lobe: str = eqx.field(static=True, default="none")

    def __init__(self, albedo, specular=0.0, shininess=1.0, ambient=0.0, emission=0.0, lobe="none"):
        if lobe not in LOBES:
            raise InputError(f"reflectance lobe must be one of {LOBES}, got {lobe!r}")
        self.albedo, self.specular, self.shininess = _f(albedo), _f(specular), _f(shininess)
        self.ambient, self.emission, self.lobe = _f(ambient), _f(emission), lobe

    @property
    def channels(self) -> int | None:
        return self.albedo.shape[-1] if self.albedo.ndim == 3 else None


def _expand(x, like):
    """Append a channel axis to a per-pixel (H, W) map when the albedo ``like`` has one."""
    return x[..., None] if like.ndim == 3 and x.ndim == 2 else x


def shade_pixel(material: Material, normals, view, irradiance, l, e_spec, gain=1.0):
    """Pixel values of one image: g · (b + k_e + a·E + s·lobe·E').

    ``irradiance`` E and ``e_spec`` E' (H, W); ``l`` the direction to the light (H, W, 3)."""
    a = material.albedo
    out = material.ambient + material.emission + a * _expand(irradiance, a)
    if material.lobe != "none":
        lobe_fn = blinn_phong_lobe if material.lobe == "blinn_phong" else phong_lobe
        lobe = lobe_fn(normals, l, view, material.shininess)
        # the lobe only lights the front side (n·l > 0)
        lobe = jnp.where(dot(normals, l) > 0, lobe, 0.0)
        out = out + _expand(material.specular, a) * _expand(lobe * e_spec, a)
    return gain * out
