"""The renderer: (parameters, camera, mask) → images (K, H, W[, C]).

One jitted, differentiable function, vectorised over the lights with :func:`jax.vmap`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .camera import backproject, view_directions
from .geometry import normals_from_depth
from .lights import Light
from .reflectance import Material, shade_pixel

__all__ = ["SceneParams", "render", "shade_images", "render_terms"]


class SceneParams(eqx.Module):
    """Everything the images depend on: depth (H, W), material, a stacked rig of K lights and
    a per-image gain (K,)."""

    depth: Float[Array, "h w"]
    material: Material
    lights: Light
    gain: Float[Array, "k"]


def shade_images(points, normals, view, material: Material, lights: Light, gain, visibility=None):
    """Images (K, H, W[, C]) from per-pixel geometry; ``visibility`` (K, H, W) in [0, 1] is the
    cast-shadow factor (1 = lit).  Also returns the per-light irradiance (K, H, W)."""

    def one(light, g, vis):
        E = light.irradiance(points, normals)
        l, e = light.specular_source(points)
        E, e = E * vis, e * vis
        return shade_pixel(material, normals, view, E, l, e, g), E

    k = jnp.shape(gain)[0]
    vis = jnp.ones((k,) + points.shape[:-1], points.dtype) if visibility is None else jnp.asarray(visibility, points.dtype)
    return jax.vmap(one)(lights, gain, vis)


def render_terms(params: SceneParams, camera, mask=None, visibility=None):
    """Images plus diagnostic terms: ``points``, ``normals``, ``irradiance`` (K, H, W) and the
    ``attached`` (n·l > 0, irradiance > 0) mask (K, H, W)."""
    z = params.depth
    if mask is None:
        mask = jnp.ones(z.shape, bool)
    points = backproject(camera, z)
    normals = normals_from_depth(camera, z, mask)
    view = view_directions(camera, points)
    images, E = shade_images(points, normals, view, params.material, params.lights, params.gain, visibility)
    m = mask[None, :, :, None] if images.ndim == 4 else mask[None]
    images = jnp.where(m, images, 0.0)
    return {"images": images, "points": points, "normals": normals, "irradiance": E, "attached": (E > 0) & mask[None]}


@eqx.filter_jit
def render(params: SceneParams, camera, mask=None, visibility=None):
    """Render K images (K, H, W[, C]); zero outside the mask."""
    return render_terms(params, camera, mask, visibility)["images"]
