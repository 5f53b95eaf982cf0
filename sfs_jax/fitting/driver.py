"""The fit of one capture with a stated model: from a truth-free Scene and a Config to fitted
depth, albedo, specularity and lights (:class:`FitResult`).

Pipeline: :func:`sfs_jax.fitting.pyramid.crop_to_mask` → :func:`sfs_jax.fitting.light_model.model_lights` (the
light model to fit) → :func:`sfs_jax.fitting.start.initial_params` (Woodham / near-light least squares +
normal integration, or a plane, at the working distance) → per pyramid level the stages
(:func:`sfs_jax.fitting.stages.default_stages` or the config's), each a least-squares solve of
:mod:`sfs_jax.energy`'s residuals over its free variables → uncrop.  :mod:`sfs_jax.fitting` adds
the truth's opt-ins, model selection (``model: auto``) and the metrics on top.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..config import Config
from ..errors import InputError
from ..model.geometry import normals_from_depth_jit, pixels_at_cuts
from ..model.render import SceneParams, as_channels, render
from ..scene import Scene
from .depth_prior import depth_prior_report
from .discontinuities import cuts_report
from .global_light import predicted_global_light, without_global_light
from .light_model import light_model_name, model_lights
from .members import fit_level_sharded
from .metrics import metrics
from .problem import as_dtype, valid_weights
from .pyramid import crop_params, crop_to_mask, prolong_params, pyramid, uncrop, uncrop_params
from .sharding import device_count, row_mesh
from .stages import check_finite_stages, default_stages, fit_level
from .start import initial_params

__all__ = [
    "FitResult",
    "FitStart",
    "choose_global_light",
    "finish_fit",
    "fit_inputs",
    "global_light_of",
    "level_tag",
    "level_template",
    "observed_rmse",
    "refit_without_global_light",
    "start_fit",
]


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
    #: (2, H, W) bool, the neighbour pairs cut at a depth discontinuity (:attr:`Scene.cuts`;
    #: ``model.discontinuities: detect``), None without
    cuts: np.ndarray | None = None

    @property
    def discontinuities(self) -> np.ndarray | None:
        """(H, W) bool: the pixels at a cut pair (``discontinuities.png``), None without cuts."""
        if self.cuts is None:
            return None
        return pixels_at_cuts(tuple(self.cuts), np.ones(self.cuts.shape[1:], bool))  # cut pairs lie in the mask


@dataclasses.dataclass
class FitStart:
    """What a fit's stages start from (:func:`start_fit`): the cropped scene and its box, the
    pyramid levels, the start's parameters on the first level and facts about them."""

    scene: Scene
    box: tuple
    full_shape: tuple
    dtype: object
    stage_cfgs: list
    levels: list
    template: SceneParams
    init: dict
    start_depth: np.ndarray | None
    ps_normals: object
    start_median: float | None
    t_start: float


def start_fit(
    scene: Scene, cfg: Config, log: Callable | None = print, init_params: SceneParams | None = None
) -> FitStart:
    """A fit up to its first stage: crop to the mask, the pyramid, the light model and the
    start (:func:`initial_params`, or ``init_params`` on the whole grid)."""
    full_shape = scene.shape
    scene, box = crop_to_mask(scene, bucket=True)  # padded to a bucket size: nearby sizes share programs
    t_start = time.perf_counter()
    dtype = jnp.float64 if cfg.fit.dtype == "float64" else jnp.float32
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)
    stage_cfgs = cfg.fit.stages or default_stages(cfg)
    t0 = time.perf_counter()
    levels = [scene] if (not cfg.fit.refine or init_params is not None) else pyramid(scene, cfg.fit.coarse_to_fine)
    if cfg.model.discontinuities == "detect" and len(levels) > 1:
        raise InputError(
            "model.discontinuities: detect finds the steps on the full-resolution start: "
            "set fit.coarse_to_fine: 0 (or model.discontinuities: none)"
        )
    if init_params is not None:
        template = as_dtype(crop_params(init_params, box, scene.shape), dtype)
        init = {"init": "given"}
    else:
        lights = as_dtype(model_lights(scene.lights, cfg.model.light, cfg.model.light_radius_init), dtype)
        template, init = initial_params(levels[0], cfg, lights, log)
        template = as_dtype(template, dtype)
    init["seconds"] = time.perf_counter() - t0
    cuts = init.pop("cuts", None)
    if cuts is not None:
        scene = dataclasses.replace(scene, cuts=cuts)
        levels = [scene]
        init["discontinuities"] = cuts_report(cuts, scene.mask)
        if log:
            d = init["discontinuities"]
            log(
                f"  discontinuities: {d['cut_pairs_u'] + d['cut_pairs_v']} neighbour pairs cut ({100 * d['share']:.2f} %)"
            )
    init["levels"] = [list(s.shape) for s in levels]
    start_depth = np.asarray(template.depth) if len(levels) == 1 else None
    ps_normals = init.pop("normals", None)
    start_median = None
    if cfg.fit.refine:
        start_median = float(np.median(np.asarray(template.depth)[np.asarray(levels[0].mask, bool)]))
    return FitStart(
        scene,
        box,
        full_shape,
        dtype,
        stage_cfgs,
        levels,
        template,
        init,
        start_depth,
        ps_normals,
        start_median,
        t_start,
    )


def level_template(params: SceneParams, start: FitStart, i: int) -> SceneParams:
    """The start of pyramid level ``i`` > 0: level i − 1's fit prolonged, at the starting depth
    scale.  The overall scale is the least observed direction (near lights see it only through
    1/r² and the light directions), and a coarse level's block-averaged images bias it (known
    depths of a partial-depth prior observe the scale themselves: kept)."""
    lv = start.levels[i]
    template = prolong_params(params, start.levels[i - 1], lv)
    if lv.known_depth is not None:
        return template
    m = np.asarray(lv.mask, bool)
    z = np.asarray(template.depth)
    return eqx.tree_at(
        lambda p: p.depth, template, jnp.asarray(z * (start.start_median / np.median(z[m])), template.depth.dtype)
    )


def level_tag(i: int, num_levels: int) -> str:
    """The suffix of level ``i``'s stage names: ``@1/4`` for a level at a quarter resolution."""
    return "" if i == num_levels - 1 else f"@1/{2 ** (num_levels - 1 - i)}"


def fit_inputs(
    scene: Scene,
    cfg: Config,
    log: Callable | None = print,
    verbose: bool = False,
    init_params: SceneParams | None = None,
) -> FitResult:
    """Fit a scene without ground truth (:meth:`Scene.inputs`) with the model ``cfg`` states (no
    ``auto``): crop to the mask, start (:func:`initial_params`, or ``init_params`` on the whole
    grid), run the stages level by level (:func:`fit_level`; over ``fit.devices`` devices,
    :func:`sfs_jax.fitting.members.fit_level_sharded`), and uncrop.  Its metrics are the image
    RMSE only; :func:`sfs_jax.fitting.fit_scene` adds the truth's."""
    start = start_fit(scene, cfg, log, init_params)
    params, reports = start.template, []
    mesh = row_mesh(device_count(cfg))
    if cfg.fit.refine:
        for i, lv in enumerate(start.levels):
            template = start.template if i == 0 else level_template(params, start, i)
            tag = level_tag(i, len(start.levels))
            if mesh is None:
                params, reps = fit_level(lv, cfg, template, start.stage_cfgs, log, verbose, tag)
            else:
                params, reps = fit_level_sharded(lv, cfg, template, start.stage_cfgs, log, mesh, tag)
            reports += reps
    result = finish_fit(start, cfg, params, reports, log)
    if cfg.model.interreflection == "one_bounce" and cfg.fit.refine:
        result = refit_without_global_light(scene, cfg, result, log, verbose)
        result.model["interreflection"] = "one_bounce"
    elif cfg.model.interreflection == "auto" and cfg.fit.refine:
        result = choose_global_light(scene, cfg, result, log, verbose)
        result.model["interreflection"] = result.init["interreflection"]["chosen"]
    return result


#: ``model.interreflection: auto``: a predicted global light under this share of the images
#: (‖G‖ / ‖I‖) is not refitted for
MIN_GLOBAL_SHARE = 0.01
#: ... and the refit is kept when it lowers the image RMSE over the valid observations (its
#: direct prediction plus its global light against the images) by at least this fraction
MIN_GLOBAL_GAIN = 0.05


def observed_rmse(scene: Scene, cfg: Config, prediction) -> float:
    """The RMSE of ``prediction`` (the images' shape) against the images over the observations
    that carry a residual (:func:`~sfs_jax.fitting.problem.valid_weights`)."""
    w = valid_weights(scene, cfg)
    r = np.asarray(scene.images, np.float64) - np.asarray(prediction, np.float64)
    r2 = r * r if r.ndim == 3 else np.mean(r * r, -1)
    return float(np.sqrt(np.sum(w * r2) / max(float(np.sum(w)), 1.0)))


def global_light_of(scene: Scene, cfg: Config, result: FitResult) -> np.ndarray:
    """The global light of a fit (:func:`predicted_global_light` with the model's window)."""
    m = cfg.model
    return predicted_global_light(
        scene, result.depth, result.albedo, result.images, m.interreflection_radius, m.interreflection_bounces
    )


def choose_global_light(scene: Scene, cfg: Config, result: FitResult, log, verbose) -> FitResult:
    """``model.interreflection: auto``: the direct fit ``result`` unless the global light its
    shape predicts is ≥ :data:`MIN_GLOBAL_SHARE` of the images and the refit without it
    (:func:`refit_without_global_light`) lowers the image RMSE (direct + global light against
    the images) by ≥ :data:`MIN_GLOBAL_GAIN`.  The interreflection adds no parameter (the
    global light is the fit's own depth and albedo), so the RMSE is the ladder's measure.
    ``init['interreflection']`` says which was chosen and why."""
    glob = global_light_of(scene, cfg, result)
    share = float(np.linalg.norm(glob) / max(np.linalg.norm(scene.images), 1e-30))
    direct_rmse = observed_rmse(scene, cfg, result.images)
    choice = {"auto": True, "global_share": share, "direct_rmse": direct_rmse}
    if share < MIN_GLOBAL_SHARE:
        note = f"the predicted global light is {share:.2%} of the images (< {MIN_GLOBAL_SHARE:.0%}): direct light only"
        if log:
            log(f"  interreflection auto: {note}")
        result.init["interreflection"] = {**choice, "chosen": "none", "note": note}
        return result
    refit = refit_without_global_light(scene, cfg, result, log, verbose, first_global=glob)
    with_global = observed_rmse(scene, cfg, refit.images + global_light_of(scene, cfg, refit))
    pays = with_global <= (1.0 - MIN_GLOBAL_GAIN) * direct_rmse
    note = f"image RMSE {direct_rmse:.4g} direct only, {with_global:.4g} with the global light: " + (
        "one_bounce pays" if pays else f"does not pay (needs {MIN_GLOBAL_GAIN:.0%} lower)"
    )
    if log:
        log(f"  interreflection auto: {note}")
    kept = refit if pays else result
    kept.init["interreflection"] = {
        **refit.init["interreflection"],
        **choice,
        "global_rmse": with_global,
        "chosen": "one_bounce" if pays else "none",
        "note": note,
    }
    return kept


def refit_without_global_light(
    scene: Scene, cfg: Config, result: FitResult, log, verbose, first_global=None
) -> FitResult:
    """``model.interreflection: one_bounce``: rounds of predicting the global light of the
    current fit (:func:`predicted_global_light`), subtracting it from the observed images and
    refitting from the current parameters.  ``first_global``: ``result``'s global light when
    the caller has it already.  ``init['interreflection']`` records each round; the rest of
    ``init`` stays the first fit's (its start: working distance, least squares), not a refit's."""
    m = cfg.model
    start_info = dict(result.init)
    direct_only = cfg.model_copy(update={"model": m.model_copy(update={"interreflection": "none"})})
    rounds = []
    for r in range(m.interreflection_rounds):
        glob = first_global if r == 0 and first_global is not None else global_light_of(scene, cfg, result)
        share = float(np.linalg.norm(glob) / max(np.linalg.norm(np.asarray(scene.images)), 1e-30))
        if log:
            log(f"  interreflection round {r + 1}: global light {share:.1%} of the images, refitting")
        result = fit_inputs(without_global_light(scene, glob), direct_only, log, verbose, init_params=result.params)
        rounds.append({"round": r + 1, "global_share": share, "timing": result.timing})
    result.init.update(start_info)
    result.init["interreflection"] = {"rounds": rounds, "radius": m.interreflection_radius}
    return result


def finish_fit(start: FitStart, cfg: Config, params: SceneParams, reports: list, log: Callable | None) -> FitResult:
    """The :class:`FitResult` of a fit's last level's ``params`` and its stage ``reports``:
    the rendering, normals, maps, timing and model, uncropped to the whole grid."""
    scene, box, full_shape, dtype, init = start.scene, start.box, start.full_shape, start.dtype, start.init
    stage_cfgs = start.stage_cfgs
    check_finite_stages(reports)
    mask, cuts = jnp.asarray(scene.mask), scene.cut_pairs()
    camera = as_dtype(scene.camera, dtype)
    pred = np.asarray(as_channels(render(params, camera, mask, cuts=cuts), scene.images))
    depth = np.asarray(params.depth, np.float32)
    normals = np.asarray(normals_from_depth_jit(camera, params.depth, mask, cuts), np.float32)
    if not cfg.fit.refine and start.ps_normals is not None:
        # plain least squares: its normals as solved, not re-derived from the integrated depth
        normals = np.where(scene.mask[..., None], np.asarray(start.ps_normals, np.float32), normals)
    albedo = np.asarray(
        jnp.broadcast_to(params.material.albedo, scene.shape + params.material.albedo.shape[2:]), np.float32
    )
    lobe = params.material.lobe
    spec = None
    if lobe != "none":
        spec = np.asarray(jnp.broadcast_to(params.material.specular, scene.shape), np.float32)
    trials = (init.get("working_distance") or {}).get("trials", [])  # the distance trials' solves
    fit_s = sum(r.seconds for r in reports) + sum(t["fit_s"] for t in trials)
    comp_s = sum(r.compile_seconds for r in reports) + sum(t["compile_s"] for t in trials)
    trial_s = sum(t["fit_s"] + t["compile_s"] for t in trials)
    timing = {
        "init_s": init["seconds"] - trial_s,
        "fit_s": fit_s,
        "compile_s": comp_s,
        "total_s": time.perf_counter() - start.t_start,
    }
    model = {
        "light": light_model_name(params.lights),
        "reflectance": "lambert" if lobe == "none" else lobe,
        "albedo": cfg.model.albedo,
        "specular": cfg.model.specular if lobe != "none" else None,
    }
    if scene.images.ndim == 4:  # colour images: one albedo for every channel, or one per channel
        model["albedo_colour"] = "grey" if params.material.albedo.ndim == 2 else "rgb"
    if any("ambient" in st.free for st in stage_cfgs):  # an ambient offset was fitted
        model["ambient"] = float(params.material.ambient)
    scores = metrics(scene, depth, normals, albedo, pred)
    prior = depth_prior_report(scene, depth, start.start_depth)
    if prior is not None and log:
        log(
            f"  depth prior: {prior['known_depths']} known depths, RMSE {prior['rmse']:.4g} against them"
            + (f" (start {prior['start_rmse']:.4g})" if "start_rmse" in prior else "")
        )
    params = uncrop_params(params, box, full_shape)
    depth = uncrop(depth, box, full_shape, fill=float(np.median(depth)))
    normals, albedo, spec = (uncrop(a, box, full_shape) for a in (normals, albedo, spec))
    pred = uncrop(pred, box, full_shape, lead=1)
    pair_cuts = (
        None if scene.cuts is None else uncrop(np.asarray(scene.cuts, bool), box, full_shape, lead=1, fill=False)
    )
    return FitResult(params, depth, normals, albedo, spec, pred, reports, timing, model, scores, init, prior, pair_cuts)
