"""The fitter: from a Scene and a Config to fitted depth, albedo, specularity and lights.

Pipeline (each step a small function):
    scene → :func:`model_lights` (the light model to fit) → :func:`initial_params`
    (Woodham / near-light least squares + normal integration, or a plane) → stages
    (:func:`default_stages` or the config's), each an LM solve of :mod:`sfs_jax.energy`'s
    residuals over its free variables → :class:`FitResult`.

Solvers (``fit.solver``), all on the same residual function:
    ``lm``           structured LM (:mod:`sfs_jax.solvers.structured`): the pixel fields by
                     multigrid-preconditioned CG, up to :data:`MAX_SHARED` global / light
                     scalars jointly by a Schur complement (more: alternation);
    ``lm_generic``   optimistix LM with matrix-free truncated CG (the reference path);
    ``gauss_newton``, ``dogleg``  optimistix's, matrix-free CG;
    ``jaxopt_lm``    jaxopt's LevenbergMarquardt (CG);
    ``scipy_trf``    scipy ``least_squares`` TRF with the exact sparse Jacobian.

The pieces: :mod:`sfs_jax.start` (the start and its working distance), :mod:`sfs_jax.stages`
(stages and solvers), :mod:`sfs_jax.problem` (one scene's least-squares problem),
:mod:`sfs_jax.pyramid` (crop and coarse-to-fine), :mod:`sfs_jax.depth_prior`,
:mod:`sfs_jax.metrics` (the truth meets the result there only) and :mod:`sfs_jax.selection`
(``model: auto``).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .config import Config
from .depth_prior import attach_depth_prior, depth_prior_report
from .geometry import normals_from_depth
from .light_model import light_model_name, model_lights
from .metrics import metrics
from .problem import as_dtype
from .pyramid import (
    crop_params,
    crop_to_mask,
    prolong_params,
    pyramid,
    uncrop,
    uncrop_params,
)
from .render import SceneParams
from .scene import Scene
from .stages import check_finite_stages, default_stages, fit_level
from .start import initial_params, truth_start

# --------------------------------------------------------------------------- the fit


@dataclasses.dataclass
class FitResult:
    params: SceneParams
    depth: np.ndarray
    normals: np.ndarray
    albedo: np.ndarray
    specular: np.ndarray | None
    images: np.ndarray
    stages: list
    timing: dict
    model: dict
    metrics: dict
    init: dict
    #: the partial-depth prior's use (:func:`depth_prior_report`), None without one
    depth_prior: dict | None = None




def fit_scene(scene: Scene, cfg: Config, log: Callable | None = print, verbose: bool = False,
              init_params: SceneParams | None = None) -> FitResult:
    """Fit ``scene`` as ``cfg`` says; ``log`` receives one line per stage.  The fit runs on the
    mask's bounding box (:func:`crop_to_mask`); the results are on the whole image grid.

    The fit reads the scene's inputs only (:meth:`Scene.inputs`); ``scene.truth`` meets the
    result in :func:`metrics` alone.  Two config options read the truth, each an explicit
    opt-in named in ``init['truth_inputs']``: ``fit.init: truth`` and ``depth_prior.fraction``
    (as does a loader's ground-truth option, e.g. the Mitsuba loader's shadow mask).

    ``fit.coarse_to_fine: L`` fits the scene at 1/2^L, …, 1/2 resolution first, each level
    started from the one below (:func:`pyramid`, :func:`upsample_field`).  ``init_params``
    (whole-grid parameters, e.g. an earlier fit's) replaces the configured start."""
    scene = attach_depth_prior(scene, cfg)
    truth_inputs = list(scene.meta.get("truth_inputs", []))
    if (scene.meta.get("depth_prior") or {}).get("truth_derived"):
        truth_inputs.append("depth_prior.fraction")
    if init_params is None and cfg.fit.init == "truth":
        init_params = truth_start(scene, cfg)
        truth_inputs.append("fit.init: truth")
    inputs = scene.inputs()
    if init_params is None and "auto" in (cfg.model.light, cfg.model.reflectance, cfg.model.albedo,
                                          cfg.model.albedo_colour):
        from .selection import select_model

        result = select_model(inputs, cfg, log=log)
    else:
        result = _fit_inputs(inputs, cfg, log, verbose, init_params)
    init = dict(result.init)
    if cfg.fit.init == "truth":
        init["init"] = "truth"
    if truth_inputs:
        init["truth_inputs"] = truth_inputs
    scores = metrics(scene, result.depth, result.normals, result.albedo, result.images)
    return dataclasses.replace(result, metrics=scores, init=init)


def _fit_inputs(scene: Scene, cfg: Config, log, verbose, init_params) -> FitResult:
    """:func:`fit_scene` on a scene without ground truth (its metrics: the image RMSE only)."""
    full_shape = scene.shape
    scene, box = crop_to_mask(scene)
    t_start = time.perf_counter()
    dtype = jnp.float64 if cfg.fit.dtype == "float64" else jnp.float32
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)
    stage_cfgs = cfg.fit.stages or default_stages(cfg)
    reports = []
    t0 = time.perf_counter()
    levels = [scene] if (cfg.fit.method == "baseline" or init_params is not None) else \
        pyramid(scene, cfg.fit.coarse_to_fine)
    if init_params is not None:
        template = as_dtype(crop_params(init_params, box), dtype)
        init = {"init": "given"}
    else:
        lights = as_dtype(model_lights(scene.lights, cfg.model.light, cfg.model.light_radius_init), dtype)
        template, init = initial_params(levels[0], cfg, lights, log)
        template = as_dtype(template, dtype)
    init["seconds"] = time.perf_counter() - t0
    init["levels"] = [list(s.shape) for s in levels]
    start_depth = np.asarray(template.depth) if len(levels) == 1 else None
    ps_normals = init.pop("normals", None)
    if cfg.fit.method == "baseline":
        params = template
    else:
        start_median = float(np.median(np.asarray(template.depth)[np.asarray(levels[0].mask, bool)]))
        for i, lv in enumerate(levels):
            if i > 0:
                template = prolong_params(params, levels[i - 1], lv)
                # the coarse level's shape, at the starting depth scale: the overall scale is
                # the least observed direction (near lights see it only through 1/r² and the
                # light directions), and a coarse level's block-averaged images bias it
                # (known depths of a partial-depth prior observe the scale themselves: kept)
                m = np.asarray(lv.mask, bool)
                z = np.asarray(template.depth)
                if lv.known_depth is None:
                    template = eqx.tree_at(lambda p: p.depth, template,
                                           jnp.asarray(z * (start_median / np.median(z[m])), template.depth.dtype))
            tag = "" if i == len(levels) - 1 else f"@1/{2 ** (len(levels) - 1 - i)}"
            params, reps = fit_level(lv, cfg, template, stage_cfgs, log, verbose, tag)
            reports += reps
    check_finite_stages(reports)
    mask = jnp.asarray(scene.mask)
    from .render import as_channels, render

    pred = np.asarray(as_channels(render(params, as_dtype(scene.camera, dtype), mask), scene.images))
    depth = np.asarray(params.depth, np.float32)
    normals = np.asarray(normals_from_depth(as_dtype(scene.camera, dtype), params.depth, mask), np.float32)
    if cfg.fit.method == "baseline" and ps_normals is not None:
        # plain least squares: its normals as solved, not re-derived from the integrated depth
        normals = np.where(scene.mask[..., None], np.asarray(ps_normals, np.float32), normals)
    albedo = np.asarray(jnp.broadcast_to(params.material.albedo, scene.shape + params.material.albedo.shape[2:]), np.float32)
    lobe = params.material.lobe
    spec = None
    if lobe != "none":
        spec = np.asarray(jnp.broadcast_to(params.material.specular, scene.shape), np.float32)
    trials = (init.get("working_distance") or {}).get("trials", [])  # the distance trials' solves
    fit_s = sum(r.seconds for r in reports) + sum(t["fit_s"] for t in trials)
    comp_s = sum(r.compile_seconds for r in reports) + sum(t["compile_s"] for t in trials)
    trial_s = sum(t["fit_s"] + t["compile_s"] for t in trials)
    timing = {"init_s": init["seconds"] - trial_s, "fit_s": fit_s, "compile_s": comp_s,
              "total_s": time.perf_counter() - t_start}
    model = {"light": light_model_name(params.lights),
             "reflectance": "lambert" if lobe == "none" else lobe,
             "albedo": cfg.model.albedo, "specular": cfg.model.specular if lobe != "none" else None}
    if scene.images.ndim == 4:  # colour images: one albedo for every channel, or one per channel
        model["albedo_colour"] = "grey" if params.material.albedo.ndim == 2 else "rgb"
    if any("ambient" in st.free for st in stage_cfgs):  # an ambient offset was fitted
        model["ambient"] = float(params.material.ambient)
    scores = metrics(scene, depth, normals, albedo, pred)
    prior = depth_prior_report(scene, depth, start_depth)
    if prior is not None and log:
        log(f"  depth prior: {prior['known_depths']} known depths, RMSE {prior['rmse']:.4g} against them"
            + (f" (start {prior['start_rmse']:.4g})" if "start_rmse" in prior else ""))
    params = uncrop_params(params, box, full_shape)
    depth = uncrop(depth, box, full_shape, fill=float(np.median(depth)))
    normals, albedo, spec = (uncrop(a, box, full_shape) for a in (normals, albedo, spec))
    pred = uncrop(pred, box, full_shape, lead=1)
    return FitResult(params, depth, normals, albedo, spec, pred, reports, timing, model, scores, init, prior)
