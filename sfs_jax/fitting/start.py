"""The start of a fit: the working distance (refined by trials), least-squares photometric
stereo and normal integration (Woodham, near-light iterations, specular-compensated rounds),
a plane, or the truth (an explicit opt-in), and the lobe's initial strength and shininess."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..baselines import near_light_ps, woodham
from ..config import Config
from ..integration import integrate_normals
from ..model import lights as L
from ..model.reflectance import Material
from ..model.render import SceneParams, render
from ..scene import DataError, Scene
from .discontinuities import detect_cuts
from .distance import observes_scale, working_distance
from .light_model import model_lights
from .problem import as_dtype, material_from_config, valid_weights
from .stages import default_stages, fit_level

__all__ = [
    "DISTANCE_TRIALS",
    "DISTANCE_TRIAL_STEPS",
    "GIVEN_DISTANCE_TRIALS",
    "initial_params",
    "start_distance",
    "truth_start",
]


def initial_params(scene: Scene, cfg: Config, lights, log: Callable | None = None) -> tuple[SceneParams, dict]:
    """Starting depth and albedo: the baseline (least squares + integration), a plane, or (for
    tests) the truth.  Returns the parameters and facts about the start."""

    mask = jnp.asarray(scene.mask)
    images = jnp.asarray(scene.images)
    k = scene.num_images
    valid = jnp.asarray(valid_weights(scene, cfg) > 0)
    if scene.truth is not None:
        raise ValueError("initial_params reads a capture's inputs only: pass scene.inputs()")
    wd, _ = start_distance(scene, cfg, lights, log)
    z0 = wd["value"]
    info = {"init": cfg.fit.init, "init_depth": z0, "working_distance": wd}
    mode = cfg.fit.init
    lobe_at_start = None  # (s, α) the specular-compensated rounds estimated at the start's depth
    if mode == "truth":
        raise ValueError("fit.init: truth is built by fit_scene from Scene.truth (truth_start), not here")
    elif mode == "plane":
        depth = jnp.full(scene.shape, z0)
        albedo = None
    else:

        def least_squares(ims):
            if isinstance(lights, L.DirectionalLight):
                dirs = lights.direction * lights.intensity[:, None]
                n, a = woodham(ims, dirs, mask, _without_highlights(ims, valid, cfg))
                z = integrate_normals(n, mask, scene.camera, method=cfg.fit.integrator, median_depth=z0)
                return n, a, z
            return near_light_ps(
                ims,
                lights,
                scene.camera,
                mask,
                z0,
                iterations=cfg.fit.baseline_iterations,
                valid=_without_highlights(ims, valid, cfg),
                method=cfg.fit.integrator,
            )

        normals, albedo, depth = least_squares(images)
        if cfg.model.reflectance in ("blinn_phong", "phong"):
            # specular-compensated least squares: the lobe estimated at the current shape is
            # taken off the images and the Lambert solve repeated on what is left.  A round is
            # kept only while the images' residual (per-pixel Lambert + the lobe) falls: a broad
            # lobe is nearly a Lambert term, its estimate can overshoot, and the rounds then
            # diverge (s = 0.3, α = 5 at 64²: s 0.57, 1.2, 3.6 and depths from 1e-13 to 3e19)
            kept = None  # (residual, (normals, albedo, depth), (s, α)) of the last round kept
            for i in range(SPECULAR_REFINE + 1):
                zc = jnp.where(mask & jnp.isfinite(depth) & (depth > 0), depth, z0)
                est = _estimate_lobe(scene, cfg, zc, albedo, lights, valid, return_image=True)
                if est is None or (kept is not None and not est[3] < kept[0]):
                    # no lobe at this shape, or this round explains the images worse than the last
                    if kept is not None:
                        normals, albedo, depth = kept[1]
                    break
                kept = (est[3], (normals, albedo, depth), est[:2])
                if i == SPECULAR_REFINE:
                    break
                sp, _, f, _ = est
                f = jnp.asarray(f, images.dtype)
                comp = images - sp * (f if images.ndim == 3 else f[..., None])
                normals, albedo, depth = least_squares(comp)
            # the kept round's (s, α) was estimated at the start's depth: the lobe's start below,
            # unless that depth moves (an orthographic shift, the partial-depth prior's alignment)
            if kept is not None and not scene.camera.orthographic and scene.known_depth is None:
                lobe_at_start = kept[2]
        if cfg.model.discontinuities == "detect":
            # the steps the bilateral integration of these normals finds, and its depth, which keeps them
            info["cuts"], depth = detect_cuts(normals, mask, scene.camera, z0)
            depth = jnp.asarray(depth, images.dtype)
        if scene.camera.orthographic:
            # orthographic depth has a free shift: keep every point in front of the camera
            nearest = jnp.min(jnp.where(mask, depth, jnp.inf))
            depth = depth + jnp.maximum(0.0, 0.1 * z0 - nearest)
        depth = jnp.where(mask, depth, z0)
        info["normals"] = normals  # the least-squares normals: the result of fit.refine: false
    depth = jnp.where(mask & jnp.isfinite(depth) & (depth > 0), depth, z0)
    if scene.known_depth is not None:
        depth, info["depth_prior_alignment"] = _align_to_known_depth(depth, scene)
    if albedo is None:
        # a plane start: the uniform albedo that best matches the images at the starting depth
        ones = Material(jnp.ones(scene.shape), lobe="none")
        pred = render(SceneParams(depth, ones, lights, jnp.ones(k)), scene.camera, mask)
        pim = pred if pred.ndim == 3 else pred[..., 0]
        im = images if images.ndim == 3 else images.mean(-1)
        a = jnp.sum(jnp.where(valid, pim * im, 0.0)) / jnp.maximum(jnp.sum(jnp.where(valid, pim * pim, 0.0)), 1e-12)
        albedo = jnp.full(scene.shape, a)
        if images.ndim == 4:
            albedo = jnp.repeat(albedo[..., None], images.shape[-1], -1)
    material = _start_material(scene, cfg, albedo)
    if material.lobe != "none":
        est = lobe_at_start or _estimate_lobe(scene, cfg, depth, albedo, lights, valid)
        if est is not None:
            spec, shin = est
            info["specular_init"], info["shininess_init"] = spec, shin
            spec = jnp.full(jnp.shape(material.specular), spec, material.albedo.dtype)
            material = eqx.tree_at(
                lambda m: (m.specular, m.shininess), material, (spec, jnp.asarray(shin, material.albedo.dtype))
            )
    params = SceneParams(depth, material, lights, jnp.ones(k))
    return params, info


def _start_material(scene: Scene, cfg: Config, albedo) -> Material:
    """The start's material from an albedo map: positive and finite, one value per pixel for a
    grey albedo of colour images, the median for a uniform albedo; the lobe at its initial values."""
    mask = jnp.asarray(scene.mask)
    albedo = jnp.where(jnp.isfinite(albedo) & (albedo > 1e-4), albedo, 1e-4)
    if cfg.model.albedo_colour == "grey" and albedo.ndim == 3:
        # one albedo for every channel: the least-squares value over the channels of a pixel
        # is the mean of the per-channel ones weighted by their shading, ≈ their mean
        albedo = jnp.mean(albedo, -1)
    if cfg.model.albedo == "uniform":
        am = jnp.where(mask if albedo.ndim == 2 else mask[..., None], albedo, jnp.nan)
        albedo = jnp.broadcast_to(jnp.nanmedian(am, axis=(0, 1)), albedo.shape)
    return material_from_config(scene, cfg, albedo)


def truth_start(scene: Scene, cfg: Config) -> SceneParams:
    """``fit.init: truth``, an explicit opt-in for solver tests: the true depth and albedo (0.5
    where the truth has none) with the configured light model.  The report names it truth-derived."""
    t = scene.truth
    if t is None or t.depth is None:
        raise DataError("fit.init: truth needs ground-truth depth in the data; use baseline or plane")
    albedo = jnp.asarray(t.albedo) if t.albedo is not None else jnp.full(scene.shape, 0.5)
    lights = model_lights(scene.lights, cfg.model.light, cfg.model.light_radius_init)
    # outside the mask (and wherever the truth has no surface) the depth is the mask's median:
    # log depth needs z > 0 at every pixel the stencil reads
    z = jnp.asarray(t.depth)
    mask = jnp.asarray(scene.mask)
    z = jnp.where(mask & jnp.isfinite(z) & (z > 0), z, jnp.median(z[mask]))
    return SceneParams(z, _start_material(scene, cfg, albedo), lights, jnp.ones(scene.num_images))


def _align_to_known_depth(depth, scene: Scene):
    """The start moved onto the partial-depth prior's known depths: shifted (orthographic, where
    the images do not observe a depth offset) or scaled (perspective, where directional lights
    do not observe the depth scale and near lights observe it weakly) by the weighted least-squares
    fit to them.  Returns the depth and what was done."""
    w = scene.known_depth_weights()
    sel = w > 0
    if not sel.any():
        return depth, None
    d = np.asarray(depth, np.float64)
    k = np.asarray(scene.known_depth, np.float64)
    ws, ds, ks = w[sel], d[sel], k[sel]
    m = np.asarray(scene.mask, bool)
    if scene.camera.orthographic:
        shift = float(np.sum(ws * (ks - ds)) / np.sum(ws))
        return jnp.where(m, depth + jnp.asarray(shift, depth.dtype), depth), {"shift": shift}
    scale = float(np.sum(ws * ks * ds) / max(np.sum(ws * ds * ds), 1e-300))
    if not (np.isfinite(scale) and scale > 0):
        return depth, None
    return jnp.where(m, depth * jnp.asarray(scale, depth.dtype), depth), {"scale": scale}


#: rounds of specular-compensated least squares in the start of a specular model
SPECULAR_REFINE = 3

#: observations per pixel the least-squares start of a specular model leaves out (the brightest)
HIGHLIGHT_DROP = 2


def _without_highlights(images, valid, cfg: Config):
    """``valid`` less each pixel's :data:`HIGHLIGHT_DROP` brightest observations when the model
    has a specular lobe (classic photometric stereo's highlight rejection): least squares
    otherwise bends the normals and albedo towards the highlights, and the fit starts in the
    wrong basin.  At least 3 valid observations per pixel are kept; Lambert models are
    unchanged."""
    if cfg.model.reflectance not in ("blinn_phong", "phong"):
        return valid
    grey = images if images.ndim == 3 else images.mean(-1)
    k = grey.shape[0]
    drop = min(HIGHLIGHT_DROP, max(k - 5, 0))
    if drop == 0:
        return valid
    g = jnp.where(valid, grey, -jnp.inf)
    # rank of each observation from the brightest (0) down, among the valid ones
    rank = jnp.argsort(jnp.argsort(-g, axis=0), axis=0)
    count = jnp.sum(valid, axis=0)
    d = jnp.clip(count - 3, 0, drop)
    return valid & (rank >= d[None])


@eqx.filter_jit
def _lobe_images(depth, shininess, lights, camera, mask, lobe: str):
    """The images of the lobe alone, s = 1, albedo 0 (grey: (K, H, W)); one compile for every α."""
    ones = jnp.ones(depth.shape, depth.dtype)
    k = jnp.shape(jax.tree.leaves(lights)[0])[0]
    on = render(
        SceneParams(depth, Material(ones, 1.0, shininess, lobe=lobe), lights, jnp.ones(k, depth.dtype)), camera, mask
    )
    off = render(
        SceneParams(depth, Material(ones, 0.0, shininess, lobe=lobe), lights, jnp.ones(k, depth.dtype)), camera, mask
    )
    d = on - off
    return d if d.ndim == 3 else d[..., 0]


#: shininess values the start of a specular model chooses from
_SHININESS_GRID = np.geomspace(1.0, 500.0, 48)


def _estimate_lobe(scene: Scene, cfg: Config, depth, albedo, lights, valid, return_image: bool = False):
    """A start (s, α) for the global specular strength s and shininess α at the least-squares shape,
    by variable projection: for each α of a grid, the per-pixel albedo and the global s that
    best explain the images (I_k = a·E_k + s·f_k(α), linear in both) are solved in closed
    form; the α of least residual wins.  The config's values are kept when it sets them
    (``model.specular_init``/``shininess_init``) or when the images show no lobe (s ≤ 0).

    Without this the fit starts at s = 0.1, α = 20 against highlights of s = 0.5, α = 30: the
    pixel step bends shape and albedo to the wrong lobe, the depth scale drifts (relative
    depth error 0.15 at 32²) and the alternation stalls at 2.5–5.6°, where a fit from the
    estimated lobe reaches < 0.2° (tests/test_fit.py::test_blinn_phong_highlights_are_fitted).

    ``return_image``: (s, α, the lobe images f at α, the residual Σ(y − a·E − s·f)²).  None
    where no α gives s > 0."""
    fixed = cfg.model.model_fields_set & {"specular_init", "shininess_init"}
    if fixed == {"specular_init", "shininess_init"}:
        return None
    mask = np.asarray(scene.mask, bool)
    images = np.asarray(scene.images, np.float64)
    grey = images if images.ndim == 3 else images.mean(-1)
    w = np.asarray(valid, bool) & mask[None]
    k = scene.num_images
    cam = scene.camera
    ones = jnp.ones(scene.shape, jnp.asarray(depth).dtype)
    lam = np.asarray(render(SceneParams(depth, Material(ones, lobe="none"), lights, jnp.ones(k)), cam, scene.mask))
    lam = lam if lam.ndim == 3 else lam[..., 0]
    lam = np.where(w, lam, 0.0)
    y = np.where(w, grey, 0.0)
    den = np.maximum(np.sum(lam * lam, 0), 1e-30)

    def perp(x):  # x less its projection on each pixel's Lambert column E
        return x - lam * (np.sum(lam * x, 0) / den)[None]

    yp = perp(y)
    lobe = cfg.model.reflectance

    def trial(alpha):  # (cost, s, α, lobe image f) of the best s at this α, or None
        f = np.asarray(_lobe_images(depth, jnp.asarray(alpha, ones.dtype), lights, cam, jnp.asarray(scene.mask), lobe))
        f = np.where(w, f, 0.0)
        fp = perp(f)
        ff = float(np.sum(fp * fp))
        if ff <= 0:
            return None
        s = cfg.model.specular_init if "specular_init" in fixed else float(np.sum(fp * yp)) / ff
        return (float(np.sum((yp - s * fp) ** 2)), s, float(alpha), f) if s > 0 else None

    if "shininess_init" in fixed:
        grid = [cfg.model.shininess_init]
    else:
        grid = list(_SHININESS_GRID)
    tried = [t for t in map(trial, grid) if t is not None]
    best = min(tried, key=lambda t: t[0]) if tried else None
    if best is not None and "shininess_init" not in fixed:
        # a finer grid about the coarse grid's best
        step = float(_SHININESS_GRID[1] / _SHININESS_GRID[0])
        fine = [t for t in map(trial, best[2] * step ** np.linspace(-1.0, 1.0, 10)[1:-1]) if t is not None]
        best = min(fine + [best], key=lambda t: t[0])
    if best is None:
        return None
    return (best[1], best[2], best[3], best[0]) if return_image else (best[1], best[2])


#: the working-distance trials: the least-squares estimate times these (its minimum lies below
#: the true distance, at 0.45–1.25× it on independent renders, and a start at half the distance
#: can settle in a flattened shape at that depth; but under lights 20 object radii away the
#: estimate is 3× the truth, and with the least damping at 1e-12 the trials from 1×–2× slide
#: along the depth-scale valley away from it, where the one from 0.5× converges) ...
DISTANCE_TRIALS = (0.5, 1.0, 2.0**0.5, 2.0)
#: ... and a distance the user measured roughly (``data.working_distance``) times these: a
#: figure off by ×0.5 to ×2 still has a trial in the fit's basin
GIVEN_DISTANCE_TRIALS = (0.5, 2.0**-0.5, 1.0, 2.0**0.5, 2.0)
#: the fewest LM steps of a trial, whatever fit.max_steps says: a trial cut short ends short of
#: the depth its start leads to (5 steps: 5 % off on the 32² sphere, 20: 4 %, converged)
DISTANCE_TRIAL_STEPS = 20


def start_distance(scene: Scene, cfg: Config, lights, log: Callable | None = None) -> tuple[dict, Config]:
    """The working distance of the start (:func:`sfs_jax.fitting.distance.working_distance`) and the
    config that starts there.  Where the images observe the scale (a pinhole camera, near
    lights), an estimated or roughly given distance z₀ is refined by fits: from z₀ times each of
    :data:`DISTANCE_TRIALS` (estimated) or :data:`GIVEN_DISTANCE_TRIALS` (``data.working_distance``)
    the first (L2) stage is run, and the trial that ends at the lowest cost gives z₀, its fitted
    median depth (the near lights' 1/r² and directions fix the scale there).  The trials run at
    least :data:`DISTANCE_TRIAL_STEPS` steps on the data term alone (no smoothness prior)."""
    valid = jnp.asarray(valid_weights(scene, cfg) > 0)
    wd = working_distance(scene, cfg, lights, _without_highlights(jnp.asarray(scene.images), valid, cfg))
    factors = {"estimated": DISTANCE_TRIALS, "data.working_distance": GIVEN_DISTANCE_TRIALS}.get(
        wd.get("key", wd["source"])
    )
    if factors and cfg.fit.refine and observes_scale(scene, lights):
        first = (cfg.fit.stages or default_stages(cfg))[0]
        steps = max(first.max_steps or cfg.fit.max_steps, DISTANCE_TRIAL_STEPS)
        # the data term alone: a smoothness prior trades the depth scale for a smoother albedo
        # (λ_albedo 0.1 put the 32² sphere 4 % too far); with the default λ = 0 the trials run
        # the fit's own first-stage program
        first = first.model_copy(
            update={"name": "distance", "max_steps": steps, "lambda_albedo": 0.0, "lambda_specular": 0.0}
        )
        trials = []
        dtype = jnp.float64 if cfg.fit.dtype == "float64" else jnp.float32
        for f in factors:
            c = cfg.model_copy(update={"fit": cfg.fit.model_copy(update={"init_depth": wd["value"] * f})})
            template, start = initial_params(scene, c, lights)
            at = dataclasses.replace(scene, cuts=start.get("cuts", scene.cuts))
            params, reps = fit_level(at, c, as_dtype(template, dtype), [first], None, False)
            z = np.asarray(params.depth)[np.asarray(scene.mask, bool)]
            cost = reps[-1].cost if np.isfinite(reps[-1].cost) else np.inf
            trials.append(
                {
                    "start": wd["value"] * f,
                    "cost": float(cost),
                    "median_depth": float(np.median(z)),
                    "fit_s": reps[-1].seconds,
                    "compile_s": reps[-1].compile_seconds,
                }
            )
        best = min(trials, key=lambda t: t["cost"])
        first_guess = "least_squares" if wd["source"] == "estimated" else "given"
        wd = {**wd, "value": best["median_depth"], first_guess: wd["value"], "trials": trials}
        if log:
            log(
                f"  working distance {wd['value']:.4g} ({wd['source']}: {first_guess.replace('_', ' ')} "
                f"{wd[first_guess]:.4g}, refined by trials "
                + ", ".join(f"{t['start']:.3g} → {t['median_depth']:.3g} cost {t['cost']:.4g}" for t in trials)
                + ")"
            )
    return wd, cfg.model_copy(update={"fit": cfg.fit.model_copy(update={"init_depth": wd["value"]})})
