"""The global light a fit subtracts under ``model.interreflection: one_bounce``: the
interreflection of the current depth and albedo (docs/model.md, Rendering: interreflection),
lit by the fit's own direct prediction, taken off the observed images before the next round."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..model.interreflection import interreflection_from_depth
from ..scene import Scene

__all__ = ["predicted_global_light", "without_global_light"]

#: compiled once per grid and window (radius, bounces static): op by op, every channel of every
#: round re-traced and re-compiled the window's scan
global_light_jit = eqx.filter_jit(interreflection_from_depth)


def predicted_global_light(scene: Scene, depth, albedo, direct, radius: int, bounces: int) -> np.ndarray:
    """Global light (the images' shape) of a fitted ``depth`` (H, W), ``albedo`` ((H, W) or
    (H, W, C)) and direct prediction ``direct`` (K, H, W[, C]), channel by channel."""
    mask = jnp.asarray(scene.mask)
    z = jnp.asarray(np.where(scene.mask, depth, np.median(np.asarray(depth)[scene.mask])))
    direct = np.asarray(direct)
    albedo = np.asarray(albedo)

    def one(a, light):
        return np.asarray(global_light_jit(scene.camera, z, mask, jnp.asarray(a), jnp.asarray(light), radius, bounces))

    if direct.ndim == 3:
        return one(albedo if albedo.ndim == 2 else albedo.mean(-1), direct)
    return np.stack(
        [one(albedo[..., c] if albedo.ndim == 3 else albedo, direct[..., c]) for c in range(direct.shape[-1])], -1
    )


def without_global_light(scene: Scene, global_light) -> Scene:
    """``scene`` with ``global_light`` taken off its images (its valid observations unchanged)."""
    images = np.asarray(scene.images)
    return dataclasses.replace(scene, images=(images - np.asarray(global_light)).astype(images.dtype))
