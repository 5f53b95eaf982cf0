"""The renderer: (parameters, camera, mask) → images (K, H, W[, C]).

One jitted, differentiable function, vectorised over the lights with :func:`jax.vmap`.
:func:`render` itself stays pure and unchecked (it runs inside fits, under grad and vmap);
:func:`checked_render` is the front door that first runs :func:`validate_params`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..errors import InputError
from .camera import backproject, view_directions
from .geometry import normals_from_depth
from .lights import Light
from .reflectance import Material, shade_pixel

__all__ = ["SceneParams", "render", "shade_images", "render_terms", "validate_params", "checked_render"]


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
    vis = (
        jnp.ones((k,) + points.shape[:-1], points.dtype)
        if visibility is None
        else jnp.asarray(visibility, points.dtype)
    )
    return jax.vmap(one)(lights, gain, vis)


def render_terms(params: SceneParams, camera, mask=None, visibility=None, *, cuts=None, coverage=None):
    """Images plus diagnostic terms: ``points``, ``normals``, ``irradiance`` (K, H, W) and the
    ``attached`` (n·l > 0, irradiance > 0) mask (K, H, W); ``cuts`` the depth discontinuities
    no normal's differences span (:mod:`sfs_jax.model.geometry`); ``coverage`` (H, W) in [0, 1]
    the share of each pixel's footprint the surface covers (an alpha matte: < 1 at silhouettes),
    which scales the pixel's radiance, I = α·I_surface (docs/model.md, Silhouette pixels)."""
    z = params.depth
    if mask is None:
        mask = jnp.ones(z.shape, bool)
    points = backproject(camera, z)
    normals = normals_from_depth(camera, z, mask, cuts)
    view = view_directions(camera, points)
    images, E = shade_images(points, normals, view, params.material, params.lights, params.gain, visibility)
    m = mask[None, :, :, None] if images.ndim == 4 else mask[None]
    if coverage is not None:
        alpha = jnp.asarray(coverage, images.dtype)
        images = images * (alpha[None, :, :, None] if images.ndim == 4 else alpha[None])
    images = jnp.where(m, images, 0.0)
    return {"images": images, "points": points, "normals": normals, "irradiance": E, "attached": (E > 0) & mask[None]}


def as_channels(pred, images):
    """``pred`` with a channel axis broadcast to match colour ``images`` (K, H, W, C) when the
    model is grey (a grey albedo: the same prediction in every channel)."""
    if jnp.ndim(pred) == jnp.ndim(images) - 1:
        return jnp.broadcast_to(pred[..., None], jnp.shape(images))
    return pred


@eqx.filter_jit
def render(params: SceneParams, camera, mask=None, visibility=None, *, cuts=None, coverage=None):
    """Render K images (K, H, W[, C]); zero outside the mask (``cuts``, ``coverage``:
    :func:`render_terms`)."""
    return render_terms(params, camera, mask, visibility, cuts=cuts, coverage=coverage)["images"]


# --------------------------------------------------------------------------- input checks


def _is_traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def _rig_size(lights) -> int:
    """K, the common leading axis of every array in a stacked light rig."""
    leaves = [x for x in jax.tree.leaves(lights) if hasattr(x, "shape")]
    sizes = {x.shape[0] if x.ndim > 0 else None for x in leaves}
    if not leaves or len(sizes) != 1 or None in sizes:
        raise InputError(
            "params.lights must be a rig of K lights stacked along a leading axis (leading sizes "
            f"{sorted(str(k) for k in sizes)} found); build it with sfs_jax.lights.stack([...])"
        )
    return sizes.pop()


def _check_map(name, x, hw):
    """A material map is a scalar, a per-channel vector (C,), (H, W) or (H, W, C)."""
    shape = tuple(np.shape(x))
    if len(shape) <= 1 or (len(shape) in (2, 3) and shape[:2] == hw):
        return
    raise InputError(
        f"params.material.{name} has shape {shape}, which does not match the depth map {hw}: "
        f"give a scalar, a per-channel (C,) vector, an (H, W) = {hw} map or an (H, W, C) map"
    )


def validate_params(params: SceneParams, camera, mask=None, visibility=None) -> SceneParams:
    """Check that ``params`` can be rendered with ``camera`` over ``mask``; raise a ValueError
    that names the offending parameter and the fix.  Returns ``params`` unchanged.

    Shapes are always checked (they are static, even for traced arrays); values (finite,
    signs, depth in front of the camera) only where the arrays are concrete, so this may also
    be called inside jit.  Lights validate their own radii and exponents at construction.
    """
    depth = params.depth
    if np.ndim(depth) != 2:
        raise InputError(
            f"params.depth must be one (H, W) depth map, got shape {tuple(np.shape(depth))}; "
            "to render a batch of depth maps, jax.vmap over render"
        )
    hw = tuple(np.shape(depth))
    if mask is not None and tuple(np.shape(mask)) != hw:
        raise InputError(
            f"mask has shape {tuple(np.shape(mask))} but params.depth is {hw}; give a mask of the depth map's size"
        )
    mat = params.material
    albedo_shape = tuple(np.shape(mat.albedo))
    if not (albedo_shape == () or (len(albedo_shape) in (2, 3) and albedo_shape[:2] == hw)):
        raise InputError(
            f"params.material.albedo has shape {albedo_shape} but params.depth is {hw}: give a "
            f"scalar, an (H, W) = {hw} grey map or an (H, W, C) colour map"
        )
    for name in ("specular", "ambient", "emission"):
        _check_map(name, getattr(mat, name), hw)
    if np.ndim(mat.shininess) != 0:
        raise InputError(
            f"params.material.shininess must be a scalar exponent, got shape {tuple(np.shape(mat.shininess))}"
        )
    k = _rig_size(params.lights)
    gain_shape = tuple(np.shape(params.gain))
    if gain_shape != (k,):
        raise InputError(
            f"params.gain has shape {gain_shape} but there are {k} lights: give one gain per image, shape ({k},)"
        )
    if visibility is not None and tuple(np.shape(visibility)) != (k,) + hw:
        raise InputError(f"visibility has shape {tuple(np.shape(visibility))}, expected (K, H, W) = {(k,) + hw}")

    # values: only where concrete
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        if not hasattr(leaf, "shape") or _is_traced(leaf):
            continue
        bad = int(np.size(leaf) - np.isfinite(np.asarray(leaf)).sum())
        if bad:
            where = (
                " (outside the mask too: NaN there poisons the gradients; fill it with any finite depth)"
                if path[0].name == "depth"
                else ""
            )
            raise InputError(f"params{jax.tree_util.keystr(path)} contains {bad} non-finite value(s) (NaN/Inf){where}")
    if not _is_traced(mat.shininess) and float(np.asarray(mat.shininess)) < 0:
        raise InputError(
            f"params.material.shininess must be >= 0 (got {float(np.asarray(mat.shininess))}); it is the lobe's exponent α"
        )
    if not camera.orthographic and not _is_traced(depth):
        inside = np.ones(hw, bool) if mask is None or _is_traced(mask) else np.asarray(mask, bool)
        behind = int((np.asarray(depth)[inside] <= 0).sum())
        if behind:
            raise InputError(
                f"params.depth has {behind} pixel(s) with z <= 0 inside the mask: a perspective camera "
                "sees only points in front of it (z > 0); check the depth units or the mask"
            )
    return params


def checked_render(params: SceneParams, camera, mask=None, visibility=None):
    """:func:`render` after :func:`validate_params`: the entry point for user input."""
    validate_params(params, camera, mask, visibility)
    return render(params, camera, mask, visibility)
