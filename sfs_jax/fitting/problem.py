"""The least-squares problem of one scene: its residual weights, dtype and free variables
(:class:`sfs_jax.energy.Problem`)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..config import Config
from ..energy import (
    LossWeights,
    Problem,
    depth_reference,
    gauge_anchors,
    to_raw,
    uniform_albedo_raw,
)
from ..model import lights as L
from ..model.reflectance import Material
from ..model.render import SceneParams
from ..scene import DataError, Scene

__all__ = [
    "as_dtype",
    "build_problem",
    "check_free",
    "free_names",
    "image_scale",
    "material_from_config",
    "relative_depth",
    "valid_weights",
]


def material_from_config(scene: Scene, cfg: Config, albedo):
    refl = cfg.model.reflectance
    lobe = "none" if refl == "lambert" else refl
    spec = cfg.model.specular_init if lobe != "none" else 0.0
    if cfg.model.specular == "per_pixel" and lobe != "none":
        spec = jnp.full(scene.shape, spec)
    return Material(albedo, spec, cfg.model.shininess_init, 0.0, 0.0, lobe=lobe)


def as_dtype(tree, dtype):
    return jax.tree.map(lambda x: x.astype(dtype) if eqx.is_inexact_array(x) else x, tree)


def valid_weights(scene: Scene, cfg: Config):
    """(K, H, W) float: 1 where a pixel carries a residual."""
    w = np.broadcast_to(scene.mask, scene.images.shape[:3]).copy()
    if scene.valid is not None:
        w &= np.asarray(scene.valid, bool)
    im = scene.images if scene.images.ndim == 3 else scene.images.mean(-1)
    if cfg.data.saturation is not None and cfg.data.format == "synthetic":
        # loaded data: the loader marked saturation on the raw values (Scene.valid) before
        # undoing the response; generated images are their own raw values
        w &= im < cfg.data.saturation
    if cfg.fit.shadow_threshold is not None:
        w &= im > cfg.fit.shadow_threshold
    return w.astype(np.float32)


def check_free(names, template: SceneParams):
    lights = template.lights
    need = {
        "light_position": "position",
        "light_radius": "radius",
    }
    for n, attr in need.items():
        if n in names and not hasattr(lights, attr):
            raise DataError(
                f"fit variable {n!r} is not a parameter of {type(lights).__name__}; "
                f"remove it from the stage's free list or change model.light"
            )
    if ("light_axis" in names or "light_exponent" in names) and not isinstance(
        getattr(lights, "falloff", None), L.PowerFalloff
    ):
        raise DataError(
            "light_axis / light_exponent are free but the lights have no PowerFalloff (spot) model; "
            "use model.light: spot or remove them from the stage"
        )


def image_scale(scene: Scene) -> float:
    im = scene.images if scene.images.ndim == 3 else scene.images.mean(-1)
    vals = im[:, scene.mask]
    vals = vals[vals > 0]
    return float(np.median(vals)) if vals.size else 1.0


def free_names(stages) -> tuple:
    seen = []
    for s in stages:
        for n in s.free:
            if n not in seen:
                seen.append(n)
    return tuple(seen)


def build_problem(scene: Scene, cfg: Config, template: SceneParams, names) -> Problem:
    dtype = template.depth.dtype
    weights = jnp.asarray(valid_weights(scene, cfg), dtype)
    ortho_directional = scene.camera.orthographic and isinstance(template.lights, L.DirectionalLight)
    known_depth = known_weight = None
    kw = scene.known_depth_weights()
    if kw is not None and np.any(kw > 0):
        # 0 (not NaN) where unknown: the residual w·(z − ẑ) must be 0 there, not NaN
        known_depth = jnp.asarray(
            np.where(kw > 0, np.nan_to_num(np.asarray(scene.known_depth, np.float64)), 0.0), dtype
        )
        known_weight = jnp.asarray(kw, dtype)
    albedo_per_pixel = cfg.model.albedo != "uniform"
    init_raw = to_raw(template, names, cfg.fit.log_depth)
    if "albedo" in init_raw and not albedo_per_pixel:
        init_raw["albedo"] = uniform_albedo_raw(template.material.albedo, jnp.asarray(scene.mask))
    cuts = scene.cut_pairs()
    depth_ref = None
    if "depth" in init_raw and relative_depth(cfg):
        depth_ref = depth_reference(scene.camera, template.depth, scene.mask, dtype, cuts)
        init_raw["depth"] = jnp.zeros_like(init_raw["depth"])
    return Problem(
        images=jnp.asarray(scene.images, dtype),
        mask=jnp.asarray(scene.mask),
        weights=weights,
        camera=as_dtype(scene.camera, dtype),
        template=template,
        init_raw=init_raw,
        visibility=None,
        known_depth=known_depth,
        known_weight=known_weight,
        loss=LossWeights(dtype=dtype),
        log_depth=cfg.fit.log_depth,
        specular_per_pixel=cfg.model.specular == "per_pixel",
        albedo_per_pixel=albedo_per_pixel,
        # known depths fix the depth offset the images do not observe; no gauge residual then
        gauge_depth=ortho_directional and known_depth is None,
        anchors=gauge_anchors(names),
        depth_ref=depth_ref,
        log_albedo_cap=log_albedo_cap(template.material.albedo, scene.mask, cfg.loss.albedo_bound, dtype),
        cuts=None if cuts is None else tuple(jnp.asarray(c) for c in cuts),
    )


def log_albedo_cap(albedo, mask, bound: float | None, dtype):
    """log(bound · the median albedo over the mask), per channel: the cap of the albedo bound
    (``loss.albedo_bound``), from the start's albedo; None without a bound or a per-pixel albedo."""
    a = np.asarray(albedo, np.float64)
    if bound is None or a.ndim < 2:
        return None
    vals = a[np.asarray(mask, bool)]
    med = np.median(vals, axis=0) if vals.size else np.ones(a.shape[2:])
    return jnp.asarray(np.log(bound * np.maximum(med, 1e-6)), dtype)


def relative_depth(cfg: Config) -> bool:
    """Whether the depth variable is measured from the start, u = log(z/z₀)
    (:func:`sfs_jax.energy.depth_reference`): with log depth, where every stage runs the
    structured LM, whose step test measures u's steps against log z.  The other solvers'
    stopping rules are their own (relative to |u| ≈ 0 they would not fire): they keep log z."""
    solvers = {cfg.fit.solver, *(st.solver or cfg.fit.solver for st in cfg.fit.stages or [])}
    return cfg.fit.log_depth and solvers == {"lm"}
