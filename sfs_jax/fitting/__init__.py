"""The fitter's front door: :func:`fit_scene`, from a Scene and a Config to a :class:`FitResult`.

``fit_scene`` keeps the ground truth out of the fit: it builds the truth-derived opt-ins the
config names (``fit.init: truth``, ``depth_prior.fraction``), fits the scene's inputs alone
(:meth:`Scene.inputs`) — with the stated model (:func:`sfs_jax.fitting.driver.fit_inputs`) or, where a
model key says ``auto``, by climbing the model ladder (:func:`sfs_jax.fitting.selection.select_model`) —
and meets the truth only in the metrics (:func:`sfs_jax.fitting.metrics.metrics`).

Solvers (``fit.solver``), all on the same residual function (:mod:`sfs_jax.fitting.stages`):
    ``lm``           structured LM (:mod:`sfs_jax.solvers.structured`): the pixel fields by
                     multigrid-preconditioned CG, the global / light scalars jointly by a
                     Schur complement;
    ``lm_generic``   optimistix LM with matrix-free truncated CG (the reference path);
    ``gauss_newton``, ``dogleg``  optimistix's, matrix-free CG;
    ``jaxopt_lm``    jaxopt's LevenbergMarquardt (CG);
    ``scipy_trf``    scipy ``least_squares`` TRF with the exact sparse Jacobian.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from ..config import Config
from ..errors import InputError
from ..memory import available_bytes, check_fits_in_memory, fit_peak_bytes, gib
from ..model.render import SceneParams
from ..scene import Scene
from .depth_prior import attach_depth_prior
from .driver import FitResult, fit_inputs
from .metrics import metrics
from .pyramid import fit_grid_shape
from .selection import select_model
from .start import truth_start
from .tiles import fit_tiled, tiles_per_side

__all__ = ["FitResult", "fit_scene", "check_fit_memory", "selects_model", "truth_opt_ins", "with_truth_metrics"]


def check_fit_memory(scene: Scene, log: Callable | None = None) -> float:
    """The fit's estimated peak memory (:func:`sfs_jax.memory.fit_peak_bytes` over the grid it
    runs on, the mask's box padded to its bucket: :func:`fit_grid_shape`), said through ``log``;
    refused with one line, naming the ``data.downsample`` that would fit, when it exceeds the
    memory available."""
    h, w = fit_grid_shape(scene.mask)
    pixels = h * w
    k = scene.num_images
    channels = int(scene.images.shape[3]) if scene.images.ndim == 4 else 1
    need, have = fit_peak_bytes(pixels, k, channels), available_bytes()
    if log is not None:
        log(
            f"estimated peak memory {gib(need)} of {gib(have)} available ({pixels} pixels x {k} images x {channels} channels)"
        )
    fits = [f for f in range(2, 65) if fit_peak_bytes(pixels / f**2, k, channels) <= 0.9 * have]
    advice = "fit in tiles (fit.tiles: auto), " + (
        f"downsample the images (data.downsample: {fits[0]}) or fit fewer images" if fits else "or fit fewer images"
    )
    check_fits_in_memory(need, f"the fit of {pixels} pixels x {k} images", advice, have)
    return need


def fit_scene(
    scene: Scene,
    cfg: Config,
    log: Callable | None = print,
    verbose: bool = False,
    init_params: SceneParams | None = None,
) -> FitResult:
    """Fit ``scene`` as ``cfg`` says; ``log`` receives one line per stage.  The fit runs on the
    mask's bounding box (:func:`crop_to_mask`); the results are on the whole image grid.

    The fit reads the scene's inputs only (:meth:`Scene.inputs`); ``scene.truth`` meets the
    result in :func:`metrics` alone.  Two config options read the truth, each an explicit
    opt-in named in ``init['truth_inputs']``: ``fit.init: truth`` and ``depth_prior.fraction``
    (as does a loader's ground-truth option, e.g. the Mitsuba loader's shadow mask).

    ``fit.coarse_to_fine: L`` fits the scene at 1/2^L, …, 1/2 resolution first, each level
    started from the one below (:func:`pyramid`, :func:`upsample_field`).  ``init_params``
    (whole-grid parameters, e.g. an earlier fit's) replaces the configured start."""
    tiles = tiles_per_side(scene, cfg)
    if tiles == 1:
        check_fit_memory(scene, log)
    scene, inputs, init_params, truth_inputs = truth_opt_ins(scene, cfg, init_params)
    if tiles > 1:
        if selects_model(cfg) or init_params is not None:
            raise InputError(
                "fit.tiles fits a stated model from its own start: give the model keys (not auto) and fit.init baseline or plane"
            )
        result = fit_tiled(inputs, cfg, tiles, log)
    elif init_params is None and selects_model(cfg):
        result = select_model(inputs, cfg, log=log)
    else:
        result = fit_inputs(inputs, cfg, log, verbose, init_params)
    return with_truth_metrics(result, scene, cfg, truth_inputs)


def selects_model(cfg: Config) -> bool:
    """Whether a model key says ``auto`` (the fit climbs the model ladder)."""
    return "auto" in (cfg.model.light, cfg.model.reflectance, cfg.model.albedo, cfg.model.albedo_colour)


def truth_opt_ins(scene: Scene, cfg: Config, init_params: SceneParams | None = None):
    """(the scene with its partial-depth prior, its inputs alone, the start, the truth opt-ins
    used): the truth-derived inputs the config names, built before the fit sees the inputs."""
    scene = attach_depth_prior(scene, cfg)
    truth_inputs = list(scene.meta.get("truth_inputs", []))
    if (scene.meta.get("depth_prior") or {}).get("truth_derived"):
        truth_inputs.append("depth_prior.fraction")
    if init_params is None and cfg.fit.init == "truth":
        init_params = truth_start(scene, cfg)
        truth_inputs.append("fit.init: truth")
    return scene, scene.inputs(), init_params, truth_inputs


def with_truth_metrics(result: FitResult, scene: Scene, cfg: Config, truth_inputs: list) -> FitResult:
    """``result`` with the truth's metrics and the opt-ins named in its ``init``."""
    init = dict(result.init)
    if cfg.fit.init == "truth":
        init["init"] = "truth"
    if truth_inputs:
        init["truth_inputs"] = truth_inputs
    scores = metrics(scene, result.depth, result.normals, result.albedo, result.images)
    return dataclasses.replace(result, metrics=scores, init=init)
