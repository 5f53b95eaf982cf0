"""The rig's synthetic experiment and the whole analysis: a sphere of the object's size at the
object's distance rendered under the rig's area lights (Lambert) and fitted with point (or
other) light models — what the point approximation costs a fit — and :func:`analyse_rig`,
which adds the deviation summaries and the effective point lights of every light."""

from __future__ import annotations

import math
import time

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ...config import config_from_dict
from ...errors import InputError
from ...fitting import fit_scene
from ...model import lights as L
from ...model._math import safe_normalize
from ...model.camera import PinholeCamera
from ...model.lights.effective import area_radius, effective_point_light, naive_point_light
from ...model.reflectance import Material
from ...model.render import SceneParams, render
from ...outputs import machine
from ...scene import Scene, Truth
from ...synthetic import sphere_depth
from .photometry import deviation_summary, light_kind, rig_lights, working_volume
from .report import effective_light_entry, verdict
from .schema import RigConfig

__all__ = [
    "object_camera",
    "render_rig_sphere",
    "stated_median_depth",
    "rig_fit_scene",
    "point_fit_error",
    "analyse_rig",
]


def object_camera(rig: RigConfig) -> PinholeCamera:
    """Pinhole camera looking at the object: ``camera.size``², principal point at the centre,
    fx such that the object's silhouette radius is 40 % of the image (unless given)."""
    n = rig.camera.size
    alpha = math.asin(rig.object.radius / rig.object.distance)
    fx = rig.camera.fx or 0.4 * n / math.tan(alpha)
    return PinholeCamera(fx, fx, (n - 1) / 2.0, (n - 1) / 2.0)


def _stack_by_class(lights: list):
    """Group lights by class: [(indices, stacked module)] (a rig may mix spheres and discs)."""
    groups: dict = {}
    for i, l in enumerate(lights):
        groups.setdefault(type(l), []).append(i)
    return [(idx, L.stack([lights[i] for i in idx])) for idx in groups.values()]


def _intensity_scale(lights: list, centre) -> float:
    """1 / the median facing irradiance at the object centre: keeps the synthetic images near 1."""
    c = jnp.asarray(centre, jnp.float32)
    e = []
    for l in lights:
        p = naive_point_light(l)
        d = safe_normalize(p.position - c)
        e.append(float(p.irradiance(c, d)))
    return 1.0 / float(np.median(e))


def _scaled(light, s: float):
    return eqx.tree_at(lambda m: m.intensity, light, light.intensity * s)


def render_rig_sphere(rig: RigConfig, lights: list):
    """A sphere of the object's radius at the object's distance seen by :func:`object_camera`,
    uniform albedo ``analysis.albedo``, Lambert, rendered from its depth map under ``lights``
    (any mix of classes).  Returns (surface, camera, images (K, H, W), intensity scale s): the
    lights' intensities are multiplied by s (:func:`_intensity_scale`) for the rendering."""
    cam = object_camera(rig)
    n = rig.camera.size
    centre = (0.0, 0.0, rig.object.distance)
    surf = sphere_depth(cam, n, n, center=centre, radius=rig.object.radius)
    s = _intensity_scale(lights, centre)
    mat = Material(jnp.full((n, n), rig.analysis.albedo, jnp.float32), lobe="none")
    images = np.zeros((len(lights), n, n), np.float32)
    for idx, group in _stack_by_class([_scaled(l, s) for l in lights]):
        params = SceneParams(jnp.asarray(surf.depth, jnp.float32), mat, group, jnp.ones(len(idx)))
        images[idx] = np.asarray(render(params, cam, jnp.asarray(surf.mask)))
    return surf, cam, images, s


def stated_median_depth(rig: RigConfig) -> float:
    """The median depth of the stated sphere (``object.distance``, ``object.radius``) over its
    silhouette in :func:`object_camera`: the working distance the rig's config states.  (The
    nearest point, distance − radius, is 5 % short for a sphere at 5 radii, and a fit of 30
    steps does not recover the scale: 1.5° instead of 0.06° at R/d = 0.02.)"""
    n = rig.camera.size
    surf = sphere_depth(object_camera(rig), n, n, center=(0.0, 0.0, rig.object.distance), radius=rig.object.radius)
    return float(np.median(np.asarray(surf.depth)[np.asarray(surf.mask, bool)]))


def rig_fit_scene(rig: RigConfig, data_lights: list, model_lights: list | None = None, rendered=None):
    """The synthetic fit of a rig: the sphere rendered under ``data_lights``
    (:func:`render_rig_sphere`, or ``rendered`` from an earlier call) as a
    :class:`~sfs_jax.scene.Scene` whose lights are ``model_lights`` (default: the naive point
    lights, :func:`~sfs_jax.model.lights.effective.naive_point_light`; one class), and the fit's
    config: the lights held fixed, depth and albedo free, Lambert, L2, ``analysis.solver`` /
    ``max_steps``, from the near-light least-squares start at :func:`stated_median_depth` (the
    rig's stated geometry, a config figure; the rendered depth map stays truth, for the
    metrics).  Returns (scene, config)."""
    surf, cam, images, s = rendered if rendered is not None else render_rig_sphere(rig, data_lights)
    model = [naive_point_light(l) for l in data_lights] if model_lights is None else model_lights
    if len({type(m) for m in model}) != 1:
        raise InputError("the fitted light model must be of one light class")
    stacked = L.stack([_scaled(m, s) for m in model])
    a = rig.analysis
    cfg = config_from_dict(
        {
            "model": {"light": "data", "reflectance": "lambert"},
            "fit": {
                "solver": a.solver,
                "max_steps": a.max_steps,
                "multigrid": 0,
                "init_depth": stated_median_depth(rig),
            },
            "loss": {"data": "l2"},
        },
        "rig analysis",
    )
    truth = Truth(
        depth=surf.depth.astype(np.float32),
        normals=surf.normals.astype(np.float32),
        albedo=np.full(surf.mask.shape, a.albedo, np.float32),
    )
    scene = Scene(images=images, mask=surf.mask, camera=cam, lights=stacked, truth=truth, name="rig_sphere").validate()
    return scene, cfg


def point_fit_error(rig: RigConfig, data_lights: list, model_lights: list | None = None, rendered=None) -> dict:
    """Mean normal error (degrees) of the fit of :func:`rig_fit_scene` (by default: the sphere
    rendered under the rig's area lights, fitted with their naive point lights).

    The error is measured against the normals of the true depth map as the model discretises
    them (``model_mean_angular_error_deg``), so a perfect light model gives ~0 (the fit's own
    convergence floor) and the rest is the cost of the light model.  Returns the error, its
    median, the error against the analytic normals, LM steps and the fit's times."""
    scene, cfg = rig_fit_scene(rig, data_lights, model_lights, rendered)
    res = fit_scene(scene, cfg, log=None)
    m = res.metrics
    return {
        "mean_deg": m["model_mean_angular_error_deg"],
        "median_deg": m["model_median_angular_error_deg"],
        "mean_vs_analytic_deg": m["mean_angular_error_deg"],
        "steps": int(sum(r.steps for r in res.stages)),
        "fit_s": res.timing["fit_s"],
        "compile_s": res.timing["compile_s"],
        "total_s": res.timing["total_s"],
    }


def analyse_rig(rig: RigConfig, log=print) -> dict:
    """Deviation summary per light, effective point lights, and the point-model (and, for
    contrast, area-model and effective-point-model) fit errors of the rig; see
    :mod:`sfs_jax.apps.rig`.  Returns the report (JSON-ready apart from the ``_lights`` and
    ``_effective`` entries that :func:`~sfs_jax.apps.rig.report.write_rig_outputs` consumes);
    ``point_ok`` is the point-model fit error below ``analysis.tolerance_deg``, the criterion
    of :func:`~sfs_jax.apps.rig.report.verdict`."""
    t0 = time.perf_counter()
    lights = rig_lights(rig)
    centre = np.array([0.0, 0.0, rig.object.distance])
    vol = working_volume(centre, rig.object.radius)
    per_light, effective, entries = [], [], []
    for i, area in enumerate(lights):
        naive = naive_point_light(area)
        dev = deviation_summary(area, naive, vol)
        eff, info = effective_point_light(area, vol)
        effective.append(eff)
        entries.append(effective_light_entry(area, eff, info))
        per_light.append(
            {
                "index": i,
                "type": light_kind(area),
                "radius": area_radius(area),
                "distance": float(np.linalg.norm(np.asarray(area.position) - centre)),
                **dev,
                "effective_rms": info["effective_rms"],
                "naive_rms": info["naive_rms"],
            }
        )
    t_dev = time.perf_counter() - t0
    if log:
        log(
            f"deviation and effective lights of {len(lights)} lights in {t_dev:.1f} s; fitting a "
            f"{rig.camera.size}x{rig.camera.size} sphere ..."
        )
    rendered = render_rig_sphere(rig, lights)
    fits = {"point": point_fit_error(rig, lights, rendered=rendered)}
    classes = {type(l) for l in lights}
    any_area = any(area_radius(l) > 0 for l in lights)
    if rig.analysis.area_fit and any_area:
        if len(classes) == 1:
            fits["area"] = point_fit_error(rig, lights, model_lights=lights, rendered=rendered)
        else:
            fits["area"] = {"skipped": "the rig mixes light classes; the fitter takes one class"}
    if rig.analysis.effective_fit and any_area:
        fits["effective_point"] = point_fit_error(rig, lights, model_lights=effective, rendered=rendered)
    worst = max(per_light, key=lambda r: r["worst_of_facing"])
    report = {
        "tolerance_deg": rig.analysis.tolerance_deg,
        "lights": per_light,
        "worst_deviation_of_facing": worst["worst_of_facing"],
        "worst_relative_deviation_60deg": max(r["worst_relative_60deg"] for r in per_light),
        "max_r_over_d": max(r["r_over_d"] for r in per_light),
        "fit": fits,
        "rig": rig.model_dump(),
        "timing": {"deviation_and_effective_s": t_dev, "total_s": time.perf_counter() - t0},
        "machine": machine(),
        "_lights": lights,
        "_effective": entries,
    }
    report["point_ok"] = bool(fits["point"]["mean_deg"] < rig.analysis.tolerance_deg)
    report["verdict"] = verdict(report)
    return report
