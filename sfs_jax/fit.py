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
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from . import lights as L
from .config import Config, DepthPriorConfig, StageConfig
from .distance import observes_scale, working_distance
from .energy import (
    PIXEL_FIELDS,
    LossWeights,
    Problem,
    depth_reference,
    gauge_anchors,
    residuals,
    to_physical,
    to_raw,
    uniform_albedo_raw,
)
from .geometry import normals_from_depth
from .losses import robust_residual
from .reflectance import Material
from .render import SceneParams
from .scene import DataError, Scene, Truth
from .solvers.structured import PixelLayout, StructuredLevenbergMarquardt

__all__ = ["FitError", "FitResult", "fit_scene", "termination", "truth_start", "start_distance", "initial_params", "model_lights", "default_stages", "metrics", "angular_error_deg",
           "attach_depth_prior", "depth_prior_report"]


class FitError(RuntimeError):
    """A fit that cannot give a result: its energy is not finite after a stage."""


def check_finite_stages(reports) -> None:
    """Raise :class:`FitError` naming the first stage whose final energy is not finite.  LM
    rejects every step whose cost is not finite, so such a stage started from a point with
    non-finite residuals and returns that point unchanged: no output of it can be trusted."""
    for r in reports:
        if not np.isfinite(r.cost):
            raise FitError(
                f"stage {r.name!r}: the energy is {r.cost} after {r.steps} steps, so its start already had non-finite "
                "residuals and every step was rejected; check the images and lights for NaN or inf values, a given "
                "start (depth <= 0, NaN albedo), or start from a plane (fit.init: plane, fit.init_depth: DISTANCE)")


# --------------------------------------------------------------------------- metrics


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
        n_model = normals_from_depth(scene.camera, jnp.asarray(t.depth, jnp.float32), jnp.asarray(m))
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
        r = (np.asarray(images_pred) - scene.images)
        r = r[w] if r.ndim == 3 else r[w]
        out["image_rmse"] = float(np.sqrt(np.mean(r**2)))
    return out


# --------------------------------------------------------------------------- model


def model_lights(lights, kind: str, radius_init: float = 0.1):
    """The light model to fit, made from the lights the data came with.

    ``data`` keeps them; ``point`` turns sphere lights into point lights at their centres (the
    R = 0 member of the family); ``sphere`` turns point lights into sphere lights of radius
    ``radius_init`` (a starting value, fitted when ``light_radius`` is free)."""
    same = {"directional": L.DirectionalLight, "sphere": L.SphereLight, "disc": L.DiscLight,
            "polygon": L.PolygonLight}
    if kind in ("data", "auto") or (kind in same and isinstance(lights, same[kind])):
        return lights
    if kind == "point":
        if isinstance(lights, L.SphereLight):
            return L.PointLight(lights.position, lights.intensity, lights.attenuation, lights.falloff)
        if isinstance(lights, L.PointLight):
            return lights
    if kind == "spot":
        if isinstance(lights, L.PointLight) and not isinstance(lights.falloff, L.Isotropic):
            return lights
    if kind == "sphere":
        if isinstance(lights, L.SphereLight):
            return lights
        if isinstance(lights, L.PointLight):
            k = lights.intensity.shape[0]
            r = jnp.full((k,), radius_init, lights.intensity.dtype)
            return L.SphereLight(lights.position, r, lights.intensity, lights.attenuation, lights.falloff)
    if kind == "directional" and isinstance(lights, L.DirectionalLight):
        return lights
    raise DataError(f"model.light = {kind!r} cannot be made from the data's {type(lights).__name__}s; "
                    f"use model.light: data, or a light file with {kind} lights")


def light_model_name(lights) -> str:
    """The light model's name as the config spells it: a point light with an emission profile
    (a :class:`~sfs_jax.lights.PowerFalloff` lobe or a :class:`~sfs_jax.lights.BeamFalloff`
    beam, e.g. Mitsuba's spot emitters) is ``spot``, as :func:`model_lights` reads it."""
    name = type(lights).__name__.replace("Light", "").lower()
    if name == "point" and not isinstance(lights.falloff, L.Isotropic):
        return "spot"
    return name


def _material(scene: Scene, cfg: Config, albedo):
    refl = cfg.model.reflectance
    lobe = "none" if refl == "lambert" else refl
    spec = cfg.model.specular_init if lobe != "none" else 0.0
    if cfg.model.specular == "per_pixel" and lobe != "none":
        spec = jnp.full(scene.shape, spec)
    return Material(albedo, spec, cfg.model.shininess_init, 0.0, 0.0, lobe=lobe)


def _as_dtype(tree, dtype):
    return jax.tree.map(lambda x: x.astype(dtype) if eqx.is_inexact_array(x) else x, tree)


def _valid_weights(scene: Scene, cfg: Config):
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


def initial_params(scene: Scene, cfg: Config, lights) -> tuple[SceneParams, dict]:
    """Starting depth and albedo: the baseline (least squares + integration), a plane, or (for
    tests) the truth.  Returns the parameters and facts about the start."""
    from .baselines import near_light_ps, woodham
    from .integration import integrate_normals

    mask = jnp.asarray(scene.mask)
    images = jnp.asarray(scene.images)
    k = scene.num_images
    valid = jnp.asarray(_valid_weights(scene, cfg) > 0)
    if scene.truth is not None:
        raise ValueError("initial_params reads a capture's inputs only: pass scene.inputs()")
    wd, _ = start_distance(scene, cfg, lights)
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
            return near_light_ps(ims, lights, scene.camera, mask, z0, iterations=cfg.fit.baseline_iterations,
                                 valid=_without_highlights(ims, valid, cfg), method=cfg.fit.integrator)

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
        if scene.camera.orthographic:
            # orthographic depth has a free shift: keep every point in front of the camera
            nearest = jnp.min(jnp.where(mask, depth, jnp.inf))
            depth = depth + jnp.maximum(0.0, 0.1 * z0 - nearest)
        depth = jnp.where(mask, depth, z0)
        info["normals"] = normals  # the least-squares normals: fit.method baseline's result
    depth = jnp.where(mask & jnp.isfinite(depth) & (depth > 0), depth, z0)
    if scene.known_depth is not None:
        depth, info["depth_prior_alignment"] = _align_to_known_depth(depth, scene)
    if albedo is None:
        # a plane start: the uniform albedo that best matches the images at the starting depth
        ones = Material(jnp.ones(scene.shape), lobe="none")
        from .render import render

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
            material = eqx.tree_at(lambda m: (m.specular, m.shininess), material,
                                   (spec, jnp.asarray(shin, material.albedo.dtype)))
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
    return _material(scene, cfg, albedo)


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
    from .render import render

    ones = jnp.ones(depth.shape, depth.dtype)
    k = jnp.shape(jax.tree.leaves(lights)[0])[0]
    on = render(SceneParams(depth, Material(ones, 1.0, shininess, lobe=lobe), lights, jnp.ones(k, depth.dtype)), camera, mask)
    off = render(SceneParams(depth, Material(ones, 0.0, shininess, lobe=lobe), lights, jnp.ones(k, depth.dtype)), camera, mask)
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
    depth error 0.15 at 32²) and the alternation stalls at 2.5–5.6° (issue 3).

    ``return_image``: (s, α, the lobe images f at α, the residual Σ(y − a·E − s·f)²).  None
    where no α gives s > 0."""
    from .render import render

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


# --------------------------------------------------------------------------- stages


def default_stages(cfg: Config) -> list[StageConfig]:
    """An L2 warm start, then the robust loss (a cold Geman–McClure start stalls), each over
    the variables the model has: depth, albedo and, for a specular model, specular strength
    and shininess.

    ``loss.anneal_eta`` gives one robust stage per η.  ``loss.anneal_lambda`` (λ_albedo large
    to small, graduated) gives one stage per λ: with the L2 data loss, L2 stages ``l2_0``,
    ``l2_1``, …; with Geman–McClure, the L2 warm start at the first (largest) λ and then one
    robust stage per λ, paired with ``anneal_eta`` element by element when both are given (the
    config checks they have one length).  A specular prior (``loss.lambda_specular`` > 0) is
    annealed by the same factors λ_i/λ_0 from ``loss.lambda_specular``."""
    free = ["depth", "albedo"]
    if cfg.model.reflectance in ("blinn_phong", "phong"):
        free += ["specular", "shininess"]
    lams = cfg.loss.anneal_lambda

    def lam_kw(lam):
        if lam is None:
            return {}
        kw = {"lambda_albedo": float(lam)}
        if cfg.loss.lambda_specular > 0:
            kw["lambda_specular"] = float(cfg.loss.lambda_specular * lam / lams[0])
        return kw

    if cfg.loss.data == "l2" and lams:
        many = len(lams) > 1
        return [StageConfig(name=f"l2_{i}" if many else "l2", free=free, loss="l2", **lam_kw(lam))
                for i, lam in enumerate(lams)]
    stages = [StageConfig(name="l2", free=free, loss="l2", **lam_kw(lams[0] if lams else None))]
    if cfg.loss.data == "geman_mcclure":
        etas = cfg.loss.anneal_eta or [cfg.loss.eta] * (len(lams) if lams else 1)
        many = len(etas) > 1
        gnc = cfg.loss.gnc if not (cfg.loss.anneal_eta or many) else "off"
        for i, (eta, lam) in enumerate(zip(etas, lams or [None] * len(etas))):
            stages.append(StageConfig(name=f"robust{i if many else ''}", free=free, loss="geman_mcclure", eta=eta,
                                      gnc=gnc, **lam_kw(lam)))
    return stages


#: graduated non-convexity (a stage's ``gnc``): the robust stage is preceded by stages at these
#: multiples of its η …
GNC_ETA_FACTORS = (8.0, 3.0)
#: … with ``gnc: auto``, when more than this fraction of the residuals exceed GNC_OUTLIER_ETAS·η
GNC_OUTLIER_FRACTION = 0.01
GNC_OUTLIER_ETAS = 3.0


@eqx.filter_jit
def energy_and_outliers(free: dict, problem: Problem, threshold):
    """(E, the fraction of the observations (weight > 0) whose image residual |Î − I| exceeds
    ``threshold``) at ``free``: one program for a stage's final cost and the outlier check of
    graduated non-convexity.  The data residual is √w·ρ(Î − I) with ρ increasing, so
    |Î − I| > t exactly where |r| > √w·ρ(t)."""
    res = residuals(free, problem)
    r = res[0]
    w = problem.weights if r.ndim == 3 else problem.weights[..., None] * jnp.ones(r.shape[-1:], r.dtype)
    t = robust_residual(jnp.asarray(threshold, r.dtype), problem.loss.eta)
    big = (jnp.abs(r) > t * jnp.sqrt(w)) & (w > 0)
    return sum(jnp.sum(x * x) for x in res), jnp.sum(big) / jnp.maximum(jnp.sum(w > 0), 1)


def _outlier_threshold(eta: float, cfg: Config, scale: float) -> float:
    return GNC_OUTLIER_ETAS * eta * (scale if cfg.loss.relative_eta else 1.0)


def gnc_stages(stage: StageConfig, raw: dict, problem: Problem, cfg: Config, scale: float,
               previous: StageReport | None = None) -> tuple[list, float | None]:
    """The stages that run for ``stage``: itself, preceded by its graduated non-convexity
    stages at η·:data:`GNC_ETA_FACTORS` when ``stage.gnc`` is "on", or "auto" and more than
    :data:`GNC_OUTLIER_FRACTION` of the residuals at ``raw`` exceed :data:`GNC_OUTLIER_ETAS`·η
    (the ``previous`` stage's own count when it measured at this η, as run_stage does at the
    configured one).  Returns (stages, the outlier fraction or None when not measured).

    Measured on the 64² heightfield lit from 50° (39 % of the pixels in a cast shadow in some
    image, 1 % noise): the L2 warm start ends at 10.9°; Geman–McClure from it at η alone
    9.7°, annealed from 8η 1.3°; on shadow-free scenes the check finds no outliers (no cost)."""
    if stage.loss != "geman_mcclure" or stage.gnc == "off":
        return [stage], None
    eta = stage.eta or cfg.loss.eta
    frac = None
    if stage.gnc == "auto":
        if previous is not None and previous.outliers is not None and eta == cfg.loss.eta:
            frac = previous.outliers
        else:
            prob = eqx.tree_at(lambda p: p.init_raw, problem, raw)
            frac = float(energy_and_outliers({n: raw[n] for n in stage.free}, prob, _outlier_threshold(eta, cfg, scale))[1])
        if frac <= GNC_OUTLIER_FRACTION:
            return [stage], frac
    pre = [stage.model_copy(update={"name": f"{stage.name}_gnc{i}", "eta": eta * f, "gnc": "off"})
           for i, f in enumerate(GNC_ETA_FACTORS)]
    return pre + [stage], frac


def with_stage_loss(problem: Problem, stage: StageConfig, cfg: Config, scale: float) -> Problem:
    """``problem`` with ``stage``'s loss weights, in the problem's dtype (float64 weights would
    promote a float32 fit's residuals when x64 is on)."""
    return eqx.tree_at(lambda p: p.loss, problem, _loss_weights(stage, cfg, scale, problem.images.dtype))


def _loss_weights(stage: StageConfig, cfg: Config, scale: float, dtype) -> LossWeights:
    lc = cfg.loss
    rel = scale if lc.relative_eta else 1.0
    eta = None
    if stage.loss == "geman_mcclure":
        eta = (stage.eta or lc.eta) * rel
    lam_a = lc.lambda_albedo if stage.lambda_albedo is None else stage.lambda_albedo
    lam_s = lc.lambda_specular if stage.lambda_specular is None else stage.lambda_specular
    prior_w = cfg.depth_prior.weight if cfg.depth_prior is not None else DepthPriorConfig.model_fields["weight"].default
    return LossWeights(eta=eta, lambda_albedo=lam_a, eta_albedo=lc.eta_albedo, lambda_specular=lam_s,
                       eta_specular=lc.eta_specular, lambda_depth=lc.lambda_depth, depth_prior_weight=prior_w,
                       dtype=dtype)


def _check_free(names, template: SceneParams):
    lights = template.lights
    need = {
        "light_position": "position",
        "light_radius": "radius",
    }
    for n, attr in need.items():
        if n in names and not hasattr(lights, attr):
            raise DataError(f"fit variable {n!r} is not a parameter of {type(lights).__name__}; "
                            f"remove it from the stage's free list or change model.light")
    if ("light_axis" in names or "light_exponent" in names) and not isinstance(getattr(lights, "falloff", None), L.PowerFalloff):
        raise DataError("light_axis / light_exponent are free but the lights have no PowerFalloff (spot) model; "
                        "use model.light: spot or remove them from the stage")


# --------------------------------------------------------------------------- solving


@dataclasses.dataclass
class StageReport:
    name: str
    free: list
    solver: str
    steps: int
    result: str
    cost: float
    seconds: float
    compile_seconds: float
    #: the fraction of the observations whose image residual exceeds 3 η (the configured η) at
    #: the stage's end: the outlier check of graduated non-convexity (``loss.gnc``)
    outliers: float | None = None


def _verbose_printer(name: str, every: int = 1):
    def verbose(**kw):
        jax.debug.print(name + " step {s}: cost {c:.6e}  step size {ss:.3g}", s=kw["num_steps"][1],
                        c=kw["loss_last_accepted_step"][1], ss=kw["step_size"][1])
    return verbose


@eqx.filter_jit
def solve_least_squares(solver, free0, problem, max_steps: int):
    """optimistix least squares of the energy's residuals: a pure, jittable function of arrays
    (so it vmaps over batches); returns the value, the step count and the result code."""
    sol = optx.least_squares(residuals, solver, free0, args=problem, max_steps=max_steps, throw=False)
    return sol.value, sol.stats["num_steps"], sol.result


def _result_name(res) -> str:
    for name in ("successful", "max_steps_reached", "nonlinear_divergence", "nonlinear_max_steps_reached"):
        if hasattr(optx.RESULTS, name) and res == getattr(optx.RESULTS, name):
            return name
    return str(res)


def _is_pixel_field(name: str, problem) -> bool:
    """Whether a variable lives on the pixel grid: a global specular strength and a uniform
    albedo are one value."""
    if name == "albedo":
        return problem.albedo_per_pixel
    return name in PIXEL_FIELDS and (name != "specular" or problem.specular_per_pixel)


def _make_optx_solver(kind, names, problem, cfg: Config, verbose):
    f = cfg.fit
    if kind == "lm":
        pix = tuple(n for n in PIXEL_FIELDS if n in names and _is_pixel_field(n, problem))
        ch = 1
        if "albedo" in pix:
            a = problem.template.material.albedo
            ch = a.shape[-1] if a.ndim == 3 else 1
        return StructuredLevenbergMarquardt(problem, PixelLayout(pix, ch), rtol=f.rtol, atol=f.atol, lambda0=f.lambda0,
                                            cg_steps=f.cg_steps, cg_rtol=f.cg_rtol, multigrid=f.multigrid,
                                            verbose=verbose)
    cg = lx.Normal(lx.CG(rtol=0.0, atol=0.0, max_steps=max(f.cg_steps, 50)))
    kw = dict(rtol=f.rtol, atol=f.atol, norm=optx.rms_norm, linear_solver=cg)
    if verbose is not None:
        kw["verbose"] = verbose
    if kind in ("lm_generic", "lm_globals"):
        if kind == "lm_globals":
            kw["linear_solver"] = lx.Normal(lx.Cholesky())
        return optx.LevenbergMarquardt(**kw)
    if kind == "gauss_newton":
        return optx.GaussNewton(**kw)
    if kind == "dogleg":
        return optx.Dogleg(**kw)
    raise ValueError(kind)


def _flat_problem(free0, problem):
    from jax.flatten_util import ravel_pytree

    x0, unravel = ravel_pytree(free0)

    def fun(x, problem):
        r = residuals(unravel(x), problem)
        return jnp.concatenate([jnp.ravel(a) for a in r])

    return x0, unravel, fun


def _solve_jaxopt(free0, problem, cfg: Config, max_steps):
    import jaxopt

    x0, unravel, fun = _flat_problem(free0, problem)
    lm = jaxopt.LevenbergMarquardt(residual_fun=fun, maxiter=max_steps, tol=cfg.fit.atol, xtol=cfg.fit.rtol,
                                   gtol=cfg.fit.atol, materialize_jac=False, jit=True)

    @jax.jit
    def run(x0, problem):
        res = lm.run(x0, problem)
        return res.params, res.state.iter_num

    x, it = run(x0, problem)
    return unravel(x), int(it), "successful" if int(it) < max_steps else "max_steps_reached"


def _solve_scipy(free0, problem, cfg: Config, max_steps):
    """scipy least_squares TRF with the exact sparse Jacobian (JAX forward mode + colouring)."""
    from .solvers.sparse_jacobian import scipy_least_squares

    return scipy_least_squares(free0, problem, cfg, max_steps)


#: compiled solves of this process, by program (a model ladder and a final refit reuse them)
_COMPILED: dict = {}


def _program_key(args) -> tuple:
    """What a compiled solve depends on: the pytree structure (static fields included), each
    array's shape and dtype, and the value of every non-array leaf."""
    leaves, treedef = jax.tree_util.tree_flatten(args)
    sig = tuple((tuple(x.shape), str(x.dtype)) if hasattr(x, "shape") and hasattr(x, "dtype") else
                ("py", type(x).__name__, x if isinstance(x, (int, float, str, bool, type(None))) else id(x))
                for x in leaves)
    return treedef, sig


def _run_solver(kind, free0, problem, cfg, max_steps, verbose, name):
    t0 = time.perf_counter()
    if kind in ("jaxopt_lm", "scipy_trf"):
        fn = _solve_jaxopt if kind == "jaxopt_lm" else _solve_scipy
        value, steps, res = fn(free0, problem, cfg, max_steps)
        dt = time.perf_counter() - t0
        return value, steps, res, dt, 0.0
    solver = _make_optx_solver(kind, free0.keys(), problem, cfg, verbose)
    key = _program_key((solver, free0, problem, max_steps))
    try:
        compiled = _COMPILED.get(key)
    except TypeError:  # an unhashable static field: compile without caching
        key, compiled = None, None
    if compiled is None:
        compiled = solve_least_squares.lower(solver, free0, problem, max_steps).compile()
        if key is not None:
            _COMPILED[key] = compiled
    compile_s = time.perf_counter() - t0
    t2 = time.perf_counter()
    value, steps, res = jax.block_until_ready(compiled(solver, free0, problem, max_steps))
    dt = time.perf_counter() - t2
    return value, int(steps), _result_name(res), dt, compile_s


#: the most scalars shared by all pixels (lights, global material, gains) that the structured
#: LM step takes jointly with the pixel fields (one more batched CG solve per scalar, then a
#: dense Schur complement); beyond it a stage alternates
MAX_SHARED = 64


def run_stage(stage: StageConfig, raw: dict, base_problem: Problem, cfg: Config, scale: float,
              log: Callable | None = None, verbose: bool = False) -> tuple[dict, StageReport]:
    """One stage: the variables in ``stage.free`` are solved, the others held at ``raw``."""
    names = tuple(stage.free)
    problem = with_stage_loss(base_problem, stage, cfg, scale)
    problem = eqx.tree_at(lambda p: p.init_raw, problem, dict(raw))
    kind = stage.solver or cfg.fit.solver
    max_steps = stage.max_steps or cfg.fit.max_steps
    pix = [n for n in names if _is_pixel_field(n, problem)]
    glob = [n for n in names if not _is_pixel_field(n, problem)]
    vb = _verbose_printer(stage.name) if verbose else None
    groups = [names]
    shared = sum(int(np.size(raw[n])) for n in glob)
    if kind == "lm" and pix and glob and shared > MAX_SHARED:
        # too many shared scalars for the structured step's dense block: alternation (shape /
        # reflectance | globals), then a joint polish on the generic path
        groups = [tuple(pix), tuple(glob)]
    steps, total_t, comp_t, res = 0, 0.0, 0.0, "successful"
    rounds = stage.rounds if len(groups) > 1 else 1
    passes = [g for _ in range(rounds) for g in groups]
    if len(groups) > 1:
        passes.append(None)  # the joint pass
    if True:
        for g in passes:
            if g is None:
                problem = eqx.tree_at(lambda p: p.init_raw, problem, dict(raw))
                value, s, res, dt, ct = _run_solver("lm_generic", {n: raw[n] for n in names}, problem, cfg,
                                                    max_steps, vb, stage.name)
                raw = {**raw, **value}
                steps, total_t, comp_t = steps + s, total_t + dt, comp_t + ct
                continue
            gkind = "lm_globals" if (kind == "lm" and not any(_is_pixel_field(n, problem) for n in g)) else kind
            problem = eqx.tree_at(lambda p: p.init_raw, problem, dict(raw))
            free0 = {n: raw[n] for n in g}
            value, s, res, dt, ct = _run_solver(gkind, free0, problem, cfg, max_steps, vb, stage.name)
            raw = {**raw, **value}
            steps += s
            total_t += dt
            comp_t += ct
    problem = eqx.tree_at(lambda p: p.init_raw, problem, dict(raw))
    cost, outliers = energy_and_outliers({n: raw[n] for n in names}, problem, _outlier_threshold(cfg.loss.eta, cfg, scale))
    rep = StageReport(stage.name, list(names), kind, steps, res, float(cost), total_t, comp_t, float(outliers))
    if log:
        log(f"  stage {stage.name:<10} solver {kind:<11} steps {steps:4d}  cost {cost:.4e}  "
            f"fit {total_t:7.2f} s  compile {comp_t:6.2f} s  ({res})")
    return raw, rep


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


def termination(stages) -> dict:
    """The fit's termination: the worst of its stages'.  ``converged`` is true when every stage
    met its tolerances (optimistix's ``successful``); otherwise ``result`` is the first other
    result and ``stages`` names the stages that ended so."""
    if not stages:
        return {"converged": True, "result": "baseline (no solver stages)", "stages": []}
    bad = [s for s in stages if s.result != "successful"]
    return {"converged": not bad, "result": bad[0].result if bad else "successful",
            "stages": [s.name for s in bad]}


def _image_scale(scene: Scene) -> float:
    im = scene.images if scene.images.ndim == 3 else scene.images.mean(-1)
    vals = im[:, scene.mask]
    vals = vals[vals > 0]
    return float(np.median(vals)) if vals.size else 1.0


def _all_names(stages) -> tuple:
    seen = []
    for s in stages:
        for n in s.free:
            if n not in seen:
                seen.append(n)
    return tuple(seen)


def build_problem(scene: Scene, cfg: Config, template: SceneParams, names) -> Problem:
    dtype = template.depth.dtype
    weights = jnp.asarray(_valid_weights(scene, cfg), dtype)
    ortho_directional = scene.camera.orthographic and isinstance(template.lights, L.DirectionalLight)
    known_depth = known_weight = None
    kw = scene.known_depth_weights()
    if kw is not None and np.any(kw > 0):
        # 0 (not NaN) where unknown: the residual w·(z − ẑ) must be 0 there, not NaN
        known_depth = jnp.asarray(np.where(kw > 0, np.nan_to_num(np.asarray(scene.known_depth, np.float64)), 0.0), dtype)
        known_weight = jnp.asarray(kw, dtype)
    albedo_per_pixel = cfg.model.albedo != "uniform"
    init_raw = to_raw(template, names, cfg.fit.log_depth)
    if "albedo" in init_raw and not albedo_per_pixel:
        init_raw["albedo"] = uniform_albedo_raw(template.material.albedo, jnp.asarray(scene.mask))
    depth_ref = None
    if "depth" in init_raw and relative_depth(cfg):
        depth_ref = depth_reference(scene.camera, template.depth, scene.mask, dtype)
        init_raw["depth"] = jnp.zeros_like(init_raw["depth"])
    return Problem(
        images=jnp.asarray(scene.images, dtype),
        mask=jnp.asarray(scene.mask),
        weights=weights,
        camera=_as_dtype(scene.camera, dtype),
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
    )


def relative_depth(cfg: Config) -> bool:
    """Whether the depth variable is measured from the start, u = log(z/z₀)
    (:func:`sfs_jax.energy.depth_reference`): with log depth, where every stage runs the
    structured LM, whose step test measures u's steps against log z.  The other solvers'
    stopping rules are their own (relative to |u| ≈ 0 they would not fire): they keep log z."""
    solvers = {cfg.fit.solver, *(st.solver or cfg.fit.solver for st in cfg.fit.stages or [])}
    return cfg.fit.log_depth and solvers == {"lm"}


def _mask_box(mask, margin: int = 2) -> tuple[slice, slice]:
    """Rows and columns of the mask's bounding box grown by ``margin`` pixels (clipped)."""
    v, u = np.nonzero(mask)
    h, w = mask.shape
    return (slice(max(int(v.min()) - margin, 0), min(int(v.max()) + margin + 1, h)),
            slice(max(int(u.min()) - margin, 0), min(int(u.max()) + margin + 1, w)))


def crop_to_mask(scene: Scene, margin: int = 2) -> tuple[Scene, tuple[slice, slice]]:
    """The scene cut to the mask's bounding box (+ ``margin``), the principal point moved by the
    cut so every pixel keeps its ray: X(u', v') of the cut is X(u' + u0, v' + v0) of the whole.
    The fit's arrays span the whole grid, so background around a small object costs time only
    (DiLiGenT's ball fills 5% of its images)."""
    rows, cols = _mask_box(scene.mask, margin)
    cut = lambda a, lead=0: None if a is None else np.asarray(a)[(slice(None),) * lead + (rows, cols)]
    cam = scene.camera
    cam = eqx.tree_at(lambda c: (c.cx, c.cy), cam, (cam.cx - cols.start, cam.cy - rows.start))
    truth = None if scene.truth is None else scene.truth.map(cut, lambda a: cut(a, 1))
    return dataclasses.replace(
        scene, images=cut(scene.images, 1), mask=cut(scene.mask), camera=cam, valid=cut(scene.valid, 1),
        truth=truth, known_depth=cut(scene.known_depth), known_weight=cut(scene.known_weight)), (rows, cols)


def _uncrop(a, box, shape, lead: int = 0, fill=0.0):
    """A cut array (lead axes, h, w, ...) pasted into a ``fill``-valued one of the whole ``shape``."""
    if a is None:
        return None
    a = np.asarray(a)
    out = np.full(a.shape[:lead] + tuple(shape) + a.shape[lead + 2:], fill, a.dtype)
    out[(slice(None),) * lead + box] = a
    return out


def _uncrop_params(params: SceneParams, box, shape) -> SceneParams:
    """Fitted parameters on the whole grid: depth (the median outside the box), per-pixel
    albedo and specular maps (0 outside)."""
    z = np.asarray(params.depth)
    depth = jnp.asarray(_uncrop(z, box, shape, fill=float(np.median(z))))
    mat = params.material
    cut_shape = z.shape
    for name in ("albedo", "specular"):
        a = getattr(mat, name)
        if jnp.ndim(a) >= 2 and tuple(jnp.shape(a)[:2]) == cut_shape:
            mat = eqx.tree_at(lambda m: getattr(m, name), mat, jnp.asarray(_uncrop(a, box, shape)))
    return eqx.tree_at(lambda p: (p.depth, p.material), params, (depth, mat))


def _crop_params(params: SceneParams, box) -> SceneParams:
    """Whole-grid parameters cut to ``box`` (the inverse of :func:`_uncrop_params`)."""
    z = params.depth
    shape = tuple(jnp.shape(z))
    mat = params.material
    for name in ("albedo", "specular"):
        a = getattr(mat, name)
        if jnp.ndim(a) >= 2 and tuple(jnp.shape(a)[:2]) == shape:
            mat = eqx.tree_at(lambda m: getattr(m, name), mat, jnp.asarray(a)[box])
    return eqx.tree_at(lambda p: (p.depth, p.material), params, (jnp.asarray(z)[box], mat))


def _fill_outside(a, mask):
    """``a`` (H, W[, C]) with every pixel outside ``mask`` set to its nearest inside pixel's
    value, so interpolation near the silhouette reads object values only."""
    from scipy import ndimage

    a = np.asarray(a)
    idx = ndimage.distance_transform_edt(~np.asarray(mask, bool), return_distances=False, return_indices=True)
    return a[idx[0], idx[1]]


def _extrapolate_ring(a, mask):
    """``a`` (H, W) with each pixel just outside ``mask`` set to the linear extrapolation
    2·a(p+d) − a(p+2d) from its inside 4-neighbours p+d (averaged over the directions that have
    two inside pixels; the neighbour's value where only one is inside), and the mask grown by
    that ring.  Keeps a field's slope across the silhouette instead of flattening it there."""
    a = np.asarray(a, np.float64)
    mask = np.asarray(mask, bool)
    h, w = mask.shape
    pad = lambda x, fill: np.pad(x, 2, constant_values=fill)  # noqa: E731
    ap, mp = pad(a, 0.0), pad(mask, False)
    num, lin, one, near = (np.zeros((h, w)) for _ in range(4))
    for dv, du in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        n1 = (slice(2 + dv, 2 + dv + h), slice(2 + du, 2 + du + w))
        n2 = (slice(2 + 2 * dv, 2 + 2 * dv + h), slice(2 + 2 * du, 2 + 2 * du + w))
        in1, in2 = mp[n1], mp[n1] & mp[n2]
        lin += np.where(in2, 2.0 * ap[n1] - ap[n2], 0.0)
        num += in2
        near += np.where(in1, ap[n1], 0.0)
        one += in1
    ring = ~mask & (one > 0)
    val = np.where(num > 0, lin / np.maximum(num, 1), near / np.maximum(one, 1))
    return np.where(ring, val, a), mask | ring


def upsample_field(a, coarse_mask, fine_shape, factor: int = 2, extrapolate: bool = False):
    """A coarse pixel field (h, w[, C]) bilinearly interpolated onto the fine grid of
    ``fine_shape``: fine pixel u sits at coarse coordinate (u − (f − 1)/2)/f, the inverse of
    :func:`sfs_jax.preprocess.downsample`'s block averaging; values outside the coarse mask are
    replaced by the nearest inside ones first.  ``extrapolate`` (a 2-D field): the ring just
    outside the mask is extrapolated linearly first (:func:`_extrapolate_ring`), so fine pixels
    beyond the coarse silhouette keep its slope — depth, whose nearest-value fill made the fine
    border flat (normals off by tens of degrees there; a Blinn–Phong fit then ran its border
    albedos away)."""
    from scipy import ndimage

    a = np.asarray(a, np.float64)
    if extrapolate:
        a, coarse_mask = _extrapolate_ring(a, coarse_mask)
    a = _fill_outside(a, coarse_mask)
    v = (np.arange(fine_shape[0]) - (factor - 1) / 2.0) / factor
    u = (np.arange(fine_shape[1]) - (factor - 1) / 2.0) / factor
    vv, uu = np.meshgrid(v, u, indexing="ij")
    one = lambda x: ndimage.map_coordinates(x, [vv, uu], order=1, mode="nearest")
    if a.ndim == 2:
        return one(a)
    return np.stack([one(a[..., c]) for c in range(a.shape[-1])], -1)


def pyramid(scene: Scene, levels: int) -> list[Scene]:
    """The scene at 1/2^levels, …, 1/2, 1 resolution (coarsest first); a level whose mask would
    vanish or fall under 16 pixels is left out."""
    from .preprocess import downsample

    out = [scene]
    for lvl in range(1, levels + 1):
        f = 2**lvl
        if min(scene.shape) // f < 4:
            break
        try:
            s = downsample(scene, f)
        except DataError:
            break
        if s.mask.sum() < 16:
            break
        out.insert(0, s)
    return out


def _prolong_params(params: SceneParams, coarse: Scene, fine: Scene) -> SceneParams:
    """A coarse level's fitted parameters as the start of the next finer level: depth and
    per-pixel material maps upsampled, lights, gains and global material kept."""
    depth = upsample_field(params.depth, coarse.mask, fine.shape, extrapolate=True)
    depth = np.where(fine.mask, depth, float(np.median(depth[fine.mask])))
    mat = params.material
    for name in ("albedo", "specular"):
        a = getattr(mat, name)
        if jnp.ndim(a) >= 2 and tuple(jnp.shape(a)[:2]) == coarse.shape:
            up = upsample_field(a, coarse.mask, fine.shape).astype(np.asarray(a).dtype)
            mat = eqx.tree_at(lambda m: getattr(m, name), mat, jnp.asarray(up))
    dtype = params.depth.dtype
    return eqx.tree_at(lambda p: (p.depth, p.material), params, (jnp.asarray(depth, dtype), mat))


# --------------------------------------------------------------------------- partial-depth prior


def _read_prior_map(path, key: str) -> np.ndarray:
    from pathlib import Path

    p = Path(path)
    if not p.is_file():
        raise DataError(f"depth_prior.{key} {str(p)!r} not found: give the path of an (H, W) .npy file")
    try:
        a = np.load(p, allow_pickle=False)
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same error for the user
        raise DataError(f"depth_prior.{key} {p}: not a readable .npy array ({type(e).__name__}: "
                        f"{str(e).splitlines()[0] if str(e) else ''}); save it with numpy.save") from None
    if a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    if a.ndim != 2 or not np.issubdtype(a.dtype, np.number):
        raise DataError(f"depth_prior.{key} {p}: expected an (H, W) array of numbers, got {a.dtype} {a.shape}")
    return np.asarray(a, np.float64)


def _prior_from_file(scene: Scene, dp) -> tuple[np.ndarray, np.ndarray | None, dict]:
    from .preprocess import downsample_known_depth

    z = _read_prior_map(dp.path, "path")
    bad = np.isinf(z) | (z < 0)
    if bad.any():
        raise DataError(f"depth_prior.path {dp.path}: {int(bad.sum())} depths are negative or infinite; depths are "
                        "camera-frame z > 0, with NaN or 0 where unknown")
    z = np.where(z > 0, z, np.nan)
    w = None
    if dp.weights is not None:
        w = _read_prior_map(dp.weights, "weights")
        if w.shape != z.shape:
            raise DataError(f"depth_prior.weights {dp.weights}: shape {w.shape} differs from depth_prior.path's "
                            f"{z.shape}; give one weight per pixel of the depth map")
        known = np.isfinite(z)
        if not np.all(np.isfinite(w[known])) or np.any(w[known] < 0):
            n = int(np.sum(~np.isfinite(w[known]) | (w[known] < 0)))
            raise DataError(f"depth_prior.weights {dp.weights}: {n} weights at known depths are negative or not "
                            "finite; give confidences >= 0")
        w = np.where(known, w, 0.0)
    h, wd = scene.shape
    f = int(scene.meta.get("downsample", 1))
    if z.shape == (h, wd):
        pass
    elif f > 1 and (z.shape[0] // f, z.shape[1] // f) == (h, wd):
        z, w = downsample_known_depth(z, w, f)  # the files' resolution: as data.downsample did the images
    else:
        at = f" ({h * f}x{wd * f} before data.downsample {f}; {h}x{wd} after)" if f > 1 else f" ({h}x{wd})"
        raise DataError(f"depth_prior.path {dp.path}: shape {z.shape[0]}x{z.shape[1]} differs from the images'"
                        f"{at}; give a depth map of the image size")
    return z, w, {"source": str(dp.path)} | ({"weights": str(dp.weights)} if dp.weights else {})


def _prior_from_truth(scene: Scene, dp) -> tuple[np.ndarray, None, dict]:
    """Samples of the true depth: the explicit opt-in ``depth_prior.fraction`` (for demos and
    tests), named truth-derived in the report."""
    if scene.truth is None or scene.truth.depth is None:
        raise DataError(f"depth_prior.fraction samples the true depth, which {scene.name!r} has none of (loaded data "
                        "without ground truth): give depth_prior.path, a .npy depth map, instead")
    m = np.asarray(scene.mask, bool)
    idx = np.flatnonzero(m)
    n = max(1, int(round(dp.fraction * idx.size)))
    rng = np.random.default_rng(dp.seed)
    pick = rng.choice(idx, size=n, replace=False)
    z = np.full(m.shape, np.nan)
    z.flat[pick] = np.asarray(scene.truth.depth, np.float64).flat[pick] + dp.noise * rng.standard_normal(n)
    return z, None, {"source": f"fraction {dp.fraction} of the true depth", "truth_derived": True,
                     "noise": dp.noise, "seed": dp.seed}


def attach_depth_prior(scene: Scene, cfg: Config) -> Scene:
    """The scene with ``cfg.depth_prior``'s known depths as ``Scene.known_depth``/``known_weight``
    (read from ``depth_prior.path`` at the image files' resolution and block-averaged as
    ``data.downsample`` did the images, or sampled from the true depth at ``depth_prior.fraction``
    of the mask pixels).  A scene that already carries known depths, or a config without the
    section, is returned as it is.  Every scene transform (downsample, crop, pyramid) carries
    them from here on."""
    dp = cfg.depth_prior
    if dp is None or scene.known_depth is not None:
        return scene
    z, w, info = _prior_from_file(scene, dp) if dp.path is not None else _prior_from_truth(scene, dp)
    out = dataclasses.replace(scene, known_depth=np.asarray(z, np.float32),
                              known_weight=None if w is None else np.asarray(w, np.float32))
    kw = out.known_depth_weights()
    n = int(np.sum(kw > 0))
    if n == 0:
        why = "all NaN or 0" if not np.isfinite(z).any() else "every known depth lies outside the mask or weighs 0"
        raise DataError(f"depth_prior.path {dp.path}: no usable known depth inside the mask ({why}); check the file "
                        "(NaN or 0 marks unknown depths) and depth_prior.weights")
    return dataclasses.replace(out, meta={**scene.meta, "depth_prior": {**info, "weight": dp.weight}})


def depth_prior_report(scene: Scene, depth, start_depth=None) -> dict | None:
    """How the partial-depth prior was used: the number of known depths (inside the mask, weight
    > 0) and the RMSE of ``depth`` (and of ``start_depth``) against them, at the fit's resolution."""
    kw = scene.known_depth_weights()
    if kw is None:
        return None
    sel = kw > 0
    k = np.asarray(scene.known_depth, np.float64)[sel]
    rmse = lambda d: float(np.sqrt(np.mean((np.asarray(d, np.float64)[sel] - k) ** 2)))  # noqa: E731
    out = dict(scene.meta.get("depth_prior", {}))
    out["known_depths"] = int(sel.sum())
    out["rmse"] = rmse(depth)
    if start_depth is not None:
        out["start_rmse"] = rmse(start_depth)
    return out


#: the working-distance trials: the least-squares estimate times these (its minimum lies below
#: the true distance, at 0.45–1.25× it on independent renders, and a start at half the distance
#: can settle in a flattened shape at that depth) ...
DISTANCE_TRIALS = (1.0, 2.0**0.5, 2.0)
#: ... and a distance the user measured roughly (``data.working_distance``) times these: a
#: figure off by ×0.5 to ×2 still has a trial in the fit's basin
GIVEN_DISTANCE_TRIALS = (0.5, 2.0**-0.5, 1.0, 2.0**0.5, 2.0)
#: the fewest LM steps of a trial, whatever fit.max_steps says: a trial cut short ends short of
#: the depth its start leads to (5 steps: 5 % off on the 32² sphere, 20: 4 %, converged)
DISTANCE_TRIAL_STEPS = 20


def start_distance(scene: Scene, cfg: Config, lights, log: Callable | None = None) -> tuple[dict, Config]:
    """The working distance of the start (:func:`sfs_jax.distance.working_distance`) and the
    config that starts there.  Where the images observe the scale (a pinhole camera, near
    lights), an estimated or roughly given distance z₀ is refined by fits: from z₀ times each of
    :data:`DISTANCE_TRIALS` (estimated) or :data:`GIVEN_DISTANCE_TRIALS` (``data.working_distance``)
    the first (L2) stage is run, and the trial that ends at the lowest cost gives z₀, its fitted
    median depth (the near lights' 1/r² and directions fix the scale there).  The trials run at
    least :data:`DISTANCE_TRIAL_STEPS` steps on the data term alone (no smoothness prior)."""
    valid = jnp.asarray(_valid_weights(scene, cfg) > 0)
    wd = working_distance(scene, cfg, lights, _without_highlights(jnp.asarray(scene.images), valid, cfg))
    factors = {"estimated": DISTANCE_TRIALS, "data.working_distance": GIVEN_DISTANCE_TRIALS}.get(
        wd.get("key", wd["source"]))
    if factors and cfg.fit.method == "lm" and observes_scale(scene, lights):
        first = (cfg.fit.stages or default_stages(cfg))[0]
        steps = max(first.max_steps or cfg.fit.max_steps, DISTANCE_TRIAL_STEPS)
        # the data term alone: a smoothness prior trades the depth scale for a smoother albedo
        # (λ_albedo 0.1 put the 32² sphere 4 % too far); with the default λ = 0 the trials run
        # the fit's own first-stage program
        first = first.model_copy(update={"name": "distance", "max_steps": steps, "lambda_albedo": 0.0,
                                         "lambda_specular": 0.0})
        trials = []
        for f in factors:
            c = cfg.model_copy(update={"fit": cfg.fit.model_copy(update={"init_depth": wd["value"] * f})})
            template, _ = initial_params(scene, c, lights)
            dtype = jnp.float64 if cfg.fit.dtype == "float64" else jnp.float32
            params, reps = _fit_level(scene, c, _as_dtype(template, dtype), [first], None, False)
            z = np.asarray(params.depth)[np.asarray(scene.mask, bool)]
            cost = reps[-1].cost if np.isfinite(reps[-1].cost) else np.inf
            trials.append({"start": wd["value"] * f, "cost": float(cost), "median_depth": float(np.median(z)),
                           "fit_s": reps[-1].seconds, "compile_s": reps[-1].compile_seconds})
        best = min(trials, key=lambda t: t["cost"])
        first_guess = "least_squares" if wd["source"] == "estimated" else "given"
        wd = {**wd, "value": best["median_depth"], first_guess: wd["value"], "trials": trials}
        if log:
            log(f"  working distance {wd['value']:.4g} ({wd['source']}: {first_guess.replace('_', ' ')} "
                f"{wd[first_guess]:.4g}, refined by trials "
                + ", ".join(f"{t['start']:.3g} → {t['median_depth']:.3g} cost {t['cost']:.4g}" for t in trials) + ")")
    return wd, cfg.model_copy(update={"fit": cfg.fit.model_copy(update={"init_depth": wd["value"]})})


def _fit_level(scene: Scene, cfg: Config, template: SceneParams, stage_cfgs, log, verbose, tag: str = ""):
    """Every stage on one scene from ``template``: the fitted parameters and stage reports."""
    names = _all_names(stage_cfgs)
    _check_free(names, template)
    problem = build_problem(scene, cfg, template, names)
    raw = dict(problem.init_raw)
    scale = _image_scale(scene)
    reports = []
    for st in stage_cfgs:
        if tag:
            st = st.model_copy(update={"name": f"{st.name}{tag}"})
        run, frac = gnc_stages(st, raw, problem, cfg, scale, reports[-1] if reports else None)
        if len(run) > 1 and log:
            why = "gnc: on" if frac is None else f"{100 * frac:.1f} % of the residuals exceed {GNC_OUTLIER_ETAS:g}η"
            log(f"  stage {st.name}: {why}: η annealed from " + ", ".join(f"{f:g}η" for f in GNC_ETA_FACTORS))
        for s in run:
            raw, rep = run_stage(s, raw, problem, cfg, scale, log=log, verbose=verbose)
            reports.append(rep)
    return to_physical(raw, problem), reports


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
        template = _as_dtype(_crop_params(init_params, box), dtype)
        init = {"init": "given"}
    else:
        lights = _as_dtype(model_lights(scene.lights, cfg.model.light, cfg.model.light_radius_init), dtype)
        wd, cfg_start = start_distance(levels[0], cfg, lights, log)
        template, init = initial_params(levels[0], cfg_start, lights)
        template = _as_dtype(template, dtype)
        init["working_distance"] = wd
    init["seconds"] = time.perf_counter() - t0
    init["levels"] = [list(s.shape) for s in levels]
    start_depth = np.asarray(template.depth) if len(levels) == 1 else None
    ps_normals = init.pop("normals", None)
    if cfg.fit.method == "baseline":
        params = template
    else:
        for i, lv in enumerate(levels):
            if i > 0:
                template = _prolong_params(params, levels[i - 1], lv)
                # the coarse level's shape, at the starting depth scale: the overall scale is
                # the least observed direction (near lights see it only through 1/r² and the
                # light directions), and a coarse level's block-averaged images bias it
                # (known depths of a partial-depth prior observe the scale themselves: kept)
                m = np.asarray(lv.mask, bool)
                z = np.asarray(template.depth)
                if lv.known_depth is None:
                    template = eqx.tree_at(lambda p: p.depth, template,
                                           jnp.asarray(z * (start_median / np.median(z[m])), template.depth.dtype))
            else:
                start_median = float(np.median(np.asarray(template.depth)[np.asarray(lv.mask, bool)]))
            tag = "" if i == len(levels) - 1 else f"@1/{2 ** (len(levels) - 1 - i)}"
            params, reps = _fit_level(lv, cfg, template, stage_cfgs, log, verbose, tag)
            reports += reps
    check_finite_stages(reports)
    mask = jnp.asarray(scene.mask)
    from .render import as_channels, render

    pred = np.asarray(as_channels(render(params, _as_dtype(scene.camera, dtype), mask), scene.images))
    depth = np.asarray(params.depth, np.float32)
    normals = np.asarray(normals_from_depth(_as_dtype(scene.camera, dtype), params.depth, mask), np.float32)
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
    params = _uncrop_params(params, box, full_shape)
    depth = _uncrop(depth, box, full_shape, fill=float(np.median(depth)))
    normals, albedo, spec = (_uncrop(a, box, full_shape) for a in (normals, albedo, spec))
    pred = _uncrop(pred, box, full_shape, lead=1)
    return FitResult(params, depth, normals, albedo, spec, pred, reports, timing, model, scores, init, prior)
