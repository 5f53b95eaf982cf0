"""Errors of a fit against the ground truth: the only place a result meets ``Scene.truth``."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..model.geometry import normals_from_depth_jit
from ..scene import Scene, Truth

__all__ = ["angular_error_deg", "metrics"]


def angular_error_deg(n_est, n_true, mask):
    """Per-pixel angle between unit normals (degrees) inside ``mask``."""
    c = np.clip(np.sum(np.asarray(n_est, np.float64) * np.asarray(n_true, np.float64), -1), -1.0, 1.0)
    return np.degrees(np.arccos(c))[np.asarray(mask, bool)]


def metrics(scene: Scene, depth, normals, albedo, images_pred=None) -> dict:
    """Errors against whatever ground truth ``scene.truth`` holds (docs/model.md, metrics), and
    the image RMSE of ``images_pred``.  The only place a fit's result meets the truth."""
    m = np.asarray(scene.mask, bool)
    out = {}
    t = scene.truth if scene.truth is not None else Truth()
    if t.normals is not None:
        err = angular_error_deg(normals, t.normals, m)
        out["mean_angular_error_deg"] = float(np.mean(err))
        out["median_angular_error_deg"] = float(np.median(err))
    if t.depth is not None and t.normals is not None:
        # against the normals of the true depth map as the model discretises them: what a
        # perfect fit reaches (the analytic normals differ at silhouettes by the discretisation)
        n_model = normals_from_depth_jit(scene.camera, jnp.asarray(t.depth, jnp.float32), jnp.asarray(m))
        err_m = angular_error_deg(normals, np.asarray(n_model), m)
        out["model_mean_angular_error_deg"] = float(np.mean(err_m))
        out["model_median_angular_error_deg"] = float(np.median(err_m))
    if t.depth is not None:
        d, g = np.asarray(depth, np.float64)[m], np.asarray(t.depth, np.float64)[m]
        out["depth_rmse"] = float(np.sqrt(np.mean((d - g) ** 2)))
        out["depth_rel_rmse"] = float(np.sqrt(np.mean(((d - g) / g) ** 2)))
        shift = np.mean(g - d)
        out["depth_rmse_after_shift"] = float(np.sqrt(np.mean((d + shift - g) ** 2)))
    if t.albedo is not None and albedo is not None:
        a, g = np.asarray(albedo, np.float64), np.asarray(t.albedo, np.float64)
        if a.ndim == 3 and g.ndim == 2:
            a = a.mean(-1)
        if g.ndim == 3 and a.ndim == 2:
            g = g.mean(-1)
        a, g = a[m], g[m]
        out["albedo_rel_error"] = float(np.mean(np.abs(a - g) / np.maximum(np.abs(g), 1e-12)))
        s = np.sum(a * g) / max(np.sum(a * a), 1e-30)
        out["albedo_rel_error_after_scale"] = float(np.mean(np.abs(s * a - g) / np.maximum(np.abs(g), 1e-12)))
    if images_pred is not None:
        w = np.broadcast_to(m, scene.images.shape[:3])
        r = np.asarray(images_pred) - scene.images
        r = r[w] if r.ndim == 3 else r[w]
        out["image_rmse"] = float(np.sqrt(np.mean(r**2)))
    return out
