"""Rig analysis: when is a point ("pinhole") light good enough?

A rig is a set of lights (spheres, discs or points: position, radius, intensity, axis, emission
falloff) and an object (its distance from the camera and its radius, which spans the working
volume).  The analysis compares every area light with its *naive point light* — the R = 0
member of its family (docs/model.md, Lights: point limit of an area light): a sphere light's
point light has the same centre, intensity and falloff; a disc light's is the point at its
centre with the emitter cosine as its falloff, f = max(-l·S, 0), which is the disc's far
field.  It answers in three ways:

* :func:`deviation_samples` / :func:`relative_deviation`: the irradiance deviation
  (E_area - E_point)/E_point over normals at angle ω from the light and positions in the
  working volume (R/d the light's radius over its distance).  Snyder's closed form says a
  sphere light *is* its point light while the whole sphere is above the horizon
  (ω ≤ π/2 - σ, σ = asin(R/d)): the deviation is exactly zero there and lives only in the band
  around the horizon; a disc deviates everywhere, by -(R/d)²/(1 + (R/d)²) on its axis
  (E = I0/(R² + d²) against I0/d²).
* :func:`point_fit_error`: the mean normal error of a point-model fit of a synthetic sphere of
  the object's size at the object's distance, rendered under the rig's area lights (Lambert,
  L2) — what the approximation costs a fit.
* :func:`effective_point_light`: the point light (position offset, intensity, attenuation
  constant a in att = a + r², emission exponent) that best mimics each area light over the
  working volume (optimistix least squares), and how much mismatch remains.

:func:`analyse_rig` runs all three; :func:`write_rig_outputs` writes ``rig_report.json``,
``deviation.png`` and ``effective_lights.json``; ``sfs-jax rig CONFIG`` is the command.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Literal

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from pydantic import Field, ValidationError, model_validator

from . import lights as L
from ._math import safe_normalize
from .config import ConfigError, _format_error, _Strict

__all__ = [
    "RigConfig",
    "load_rig",
    "rig_from_dict",
    "rig_lights",
    "naive_point_light",
    "working_volume",
    "normals_at_angle",
    "relative_deviation",
    "deviation_samples",
    "deviation_summary",
    "line_deviation_map",
    "horizon_omegas",
    "sphere_horizon_irradiance",
    "disc_axis_deviation",
    "object_camera",
    "render_rig_sphere",
    "stated_median_depth",
    "rig_fit_scene",
    "point_fit_error",
    "effective_point_light",
    "analyse_rig",
    "verdict",
    "format_table",
    "effective_light_entry",
    "plot_deviation",
    "write_rig_outputs",
]


# --------------------------------------------------------------------------- the rig description


def _check_light(kind: str, radius: float, falloff):
    """Impossible light parameters → ValueError naming the fix."""
    if kind in ("sphere", "disc") and not radius > 0:
        raise ValueError(f"a {kind} light needs radius > 0 (got {radius}); use type: point for R = 0")
    if kind == "point" and radius != 0:
        raise ValueError(f"a point light has no radius (got {radius}); use type: sphere or disc")
    if kind == "disc" and falloff is not None:
        raise ValueError("a disc light emits as a Lambertian panel (its falloff is the emitter cosine); "
                         "remove 'falloff' or use type: sphere")


class RigLight(_Strict):
    """One light of a rig, camera frame (OpenCV: x right, y down, z forward), scene units."""

    type: Literal["sphere", "disc", "point"]
    position: tuple[float, float, float]
    radius: float = 0.0
    intensity: float | None = Field(None, gt=0.0)  # default: squared distance to the object centre
    axis: tuple[float, float, float] | None = None  # default: towards the object centre
    falloff: float | None = Field(None, ge=0.0)  # emission exponent e of max(-l·S, 0)^e (sphere/point)

    @model_validator(mode="after")
    def _check(self):
        _check_light(self.type, self.radius, self.falloff)
        if self.axis is not None and not any(self.axis):
            raise ValueError("axis must be a non-zero vector")
        return self


class RigRing(_Strict):
    """K lights of one type on a ring around the optical axis (:func:`sfs_jax.synthetic.ring_positions`),
    ``distance`` from the object centre at ``polar_deg`` from the axis, aimed at the object."""

    type: Literal["sphere", "disc", "point"] = "sphere"
    num_lights: int = Field(8, ge=1, le=64)
    distance: float = Field(..., gt=0.0)
    polar_deg: float = Field(40.0, ge=0.0, lt=90.0)
    radius: float = 0.0
    intensity: float | None = Field(None, gt=0.0)
    falloff: float | None = Field(None, ge=0.0)
    azimuth0_deg: float = 0.0

    @model_validator(mode="after")
    def _check(self):
        _check_light(self.type, self.radius, self.falloff)
        return self


class RigObject(_Strict):
    """The object: a ball of ``radius`` centred ``distance`` in front of the camera (on its axis)."""

    distance: float = Field(..., gt=0.0)
    radius: float = Field(..., gt=0.0)

    @model_validator(mode="after")
    def _check(self):
        if self.radius >= self.distance:
            raise ValueError(f"object radius {self.radius} must be below its distance {self.distance} "
                             "(the camera would be inside it)")
        return self


class RigCamera(_Strict):
    """The camera of the synthetic fit: ``size``² pixels; ``fx`` (pixels) default: the object's
    image radius is 40 % of the image."""

    size: int = Field(32, ge=8, le=256)
    fx: float | None = Field(None, gt=0.0)


class RigAnalysis(_Strict):
    tolerance_deg: float = Field(0.5, gt=0.0)  # the point model is good enough below this fit error
    max_steps: int = Field(30, ge=1)
    solver: Literal["lm", "lm_generic", "scipy_trf"] = "lm"
    area_fit: bool = True  # also fit with the true area model, for contrast
    effective_fit: bool = True  # also fit with the effective point lights
    albedo: float = Field(0.7, gt=0.0)


class RigConfig(_Strict):
    lights: list[RigLight] | None = None
    ring: RigRing | None = None
    object: RigObject
    camera: RigCamera = RigCamera()
    analysis: RigAnalysis = RigAnalysis()

    @model_validator(mode="after")
    def _check(self):
        if (self.lights is None) == (self.ring is None):
            raise ValueError("give exactly one of 'lights' (a list) or 'ring' (a generator)")
        if self.lights is not None and not self.lights:
            raise ValueError("'lights' is empty: list at least one light")
        centre = np.array([0.0, 0.0, self.object.distance])
        for i, (pos, radius, typ) in enumerate(_positions_radii(self)):
            gap = float(np.linalg.norm(np.asarray(pos) - centre)) - radius - self.object.radius
            if gap <= 0:
                raise ValueError(f"light {i} ({typ}, radius {radius}) overlaps the object (ball of radius "
                                 f"{self.object.radius} at distance {self.object.distance}): move it further away")
        return self


def _positions_radii(rig: RigConfig):
    if rig.ring is not None:
        from .synthetic import ring_positions

        r = rig.ring
        pos = ring_positions(r.num_lights, r.distance, r.polar_deg, (0.0, 0.0, rig.object.distance), r.azimuth0_deg)
        return [(p, r.radius, r.type) for p in pos]
    return [(np.asarray(l.position, float), l.radius, l.type) for l in rig.lights]


def rig_from_dict(raw: dict, source: str = "rig") -> RigConfig:
    """Validate a rig description; problems raise :class:`~sfs_jax.config.ConfigError` with one
    line naming the key (unknown keys are errors)."""
    try:
        return RigConfig.model_validate(raw or {})
    except ValidationError as err:
        raise ConfigError(_format_error(err, source)) from None


def load_rig(path) -> RigConfig:
    """Read and validate a rig YAML file (see ``configs/rig_ring.yaml``)."""
    from .config import read_yaml_mapping

    raw = read_yaml_mapping(path, "rig file", "configs/rig_ring.yaml", "keys (lights or ring, object, camera, analysis)")
    return rig_from_dict(raw, str(path))


# --------------------------------------------------------------------------- lights of a rig


def _unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


def rig_lights(rig: RigConfig) -> list:
    """The rig's lights as :mod:`sfs_jax.lights` modules (one per light, unstacked).

    Defaults: intensity = squared distance from the light to the object centre (E ≈ 1 there,
    facing the light); axis = towards the object centre; falloff exponent 0 (isotropic)."""
    centre = np.array([0.0, 0.0, rig.object.distance])
    if rig.ring is not None:
        r = rig.ring
        specs = [dict(type=r.type, position=p, radius=r.radius, intensity=r.intensity, axis=None, falloff=r.falloff)
                 for p, _, _ in _positions_radii(rig)]
    else:
        specs = [l.model_dump() for l in rig.lights]
    out = []
    for s in specs:
        p = np.asarray(s["position"], np.float64)
        axis = _unit(centre - p) if s["axis"] is None else _unit(s["axis"])
        inten = float(np.sum((centre - p) ** 2)) if s["intensity"] is None else float(s["intensity"])
        if s["type"] == "disc":
            out.append(L.DiscLight(p, axis, s["radius"], inten))
            continue
        fall = L.PowerFalloff(axis, float(s["falloff"] or 0.0))
        if s["type"] == "sphere":
            out.append(L.SphereLight(p, s["radius"], inten, falloff=fall))
        else:
            out.append(L.PointLight(p, inten, falloff=fall))
    return out


def naive_point_light(light) -> L.PointLight:
    """The R = 0 member of an area light's family: a sphere light's centre with its intensity and
    falloff; a disc's centre with the emitter cosine max(-l·S, 0) as falloff (its far field,
    :class:`~sfs_jax.lights.DiscLight`).  Always a :class:`PointLight` with a
    :class:`PowerFalloff`, so the point lights of any rig stack into one module."""
    if isinstance(light, L.DiscLight):
        return L.PointLight(light.position, light.intensity, falloff=L.PowerFalloff(light.axis, 1.0))
    if isinstance(light, (L.SphereLight, L.PointLight)):
        fall = light.falloff
        if isinstance(fall, L.Isotropic):
            fall = L.PowerFalloff(jnp.array([0.0, 0.0, 1.0]), 0.0)
        return L.PointLight(light.position, light.intensity, light.attenuation, fall)
    raise TypeError(f"no point-light counterpart for {type(light).__name__}")


def _radius(light) -> float:
    return float(getattr(light, "radius", 0.0))


def _kind(light) -> str:
    return {L.SphereLight: "sphere", L.DiscLight: "disc", L.PointLight: "point"}[type(light)]


# --------------------------------------------------------------------------- deviation


def working_volume(centre, radius: float) -> np.ndarray:
    """Sample positions (21, 3) of the working volume, a ball of ``radius`` about ``centre``:
    the centre, the six points ±radius and ±radius/2 on each axis, and the eight cube corners
    at distance radius (the ball's extreme points in every octant)."""
    c = np.asarray(centre, np.float64)
    axes = np.concatenate([np.eye(3), -np.eye(3)])
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) / np.sqrt(3.0)
    offs = np.concatenate([np.zeros((1, 3)), axes, 0.5 * axes, corners])
    return c + radius * offs


def normals_at_angle(l, omega, psi):
    """Unit normals at angle ``omega`` from the unit directions ``l`` (..., 3), turned towards
    azimuth ``psi`` about l:  n = cos ω l + sin ω (cos ψ t₁ + sin ψ t₂), (t₁, t₂) ⟂ l.
    Broadcasts l (..., 1, 1, 3) against ω (W,) and ψ (A,) as the caller arranges."""
    helper = jnp.where(jnp.abs(l[..., 2:3]) < 0.9, jnp.array([0.0, 0.0, 1.0]), jnp.array([1.0, 0.0, 0.0]))
    t1 = safe_normalize(jnp.cross(l, helper))
    t2 = jnp.cross(l, t1)
    co, so = jnp.cos(omega)[..., None], jnp.sin(omega)[..., None]
    cp, sp = jnp.cos(psi)[..., None], jnp.sin(psi)[..., None]
    return co * l + so * (cp * t1 + sp * t2)


def relative_deviation(e_area, e_point, e_facing):
    """δ = (E_area - E_point)/E_point where the point light lights the surface (E_point > 0);
    beyond the point light's horizon (ω ≥ 90°, E_point = 0) an area light may still light it,
    and there δ = (E_area - E_point)/E_facing, the absolute deviation relative to the on-axis
    irradiance E_facing (the point irradiance with the normal facing the light).  The relative
    form grows without bound as ω → 90° from below (E_point → 0 while E_area does not), which
    is what a fit of grazing pixels sees; the on-axis form stays bounded."""
    lit = e_point > 1e-7 * e_facing
    return jnp.where(lit, (e_area - e_point) / jnp.where(lit, e_point, 1.0), (e_area - e_point) / e_facing)


@eqx.filter_jit
def deviation_samples(area, point, points, omegas, psis):
    """Irradiance of an area light and its point counterpart at ``points`` (P, 3) over normals at
    angles ``omegas`` (W,) (radians, from the direction to the light's centre) and azimuths
    ``psis`` (A,):  returns (E_area, E_point) (P, A, W) and E_facing (P,), the point
    irradiance with the normal facing the light."""
    l = safe_normalize(point.position - points)  # (P, 3)
    n = normals_at_angle(l[:, None, None, :], omegas[None, None, :], psis[None, :, None])  # (P, A, W, 3)
    X = jnp.broadcast_to(points[:, None, None, :], n.shape)
    e_a = area.irradiance(X, n)
    e_p = point.irradiance(X, n)
    e_f = point.irradiance(points, l)
    return e_a, e_p, e_f


def _angles(sigma_max: float, num: int = 46, band: int = 24):
    """Normal angles ω and 8 azimuths ψ: ``num`` angles evenly over [0, π/2] plus ``band``
    across the horizon band [π/2 - σ, π/2 + σ] (+5 %), where a sphere light's deviation lives
    (it is only ~2σ wide, so an even grid would step over it)."""
    s = min(1.05 * sigma_max + 1e-4, 0.5 * np.pi)
    om = np.unique(np.concatenate([np.linspace(0.0, 0.5 * np.pi, num),
                                   np.linspace(0.5 * np.pi - s, 0.5 * np.pi + s, band)]))
    return om, np.linspace(0.0, 2 * np.pi, 8, endpoint=False)


def deviation_summary(area, point, points) -> dict:
    """Worst deviations of ``area`` from ``point`` over the working-volume ``points``:

    * ``worst_of_facing``: max |E_area - E_point| / E_facing over all normals (ω up to
      π/2 + σ), the bounded measure (the verdict's "worst irradiance deviation");
    * ``worst_relative_60deg``: max |δ| = |E_area - E_point|/E_point over ω ≤ 60° (where the
      relative form is well conditioned);
    * ``axis_relative``: δ at the volume point nearest the light, facing it (ω = 0);
    * ``r_over_d``: the largest R/d over the samples (d from the light's centre)."""
    d = np.linalg.norm(np.asarray(point.position) - points, axis=-1)
    sig = float(np.arcsin(min(_radius(area) / d.min(), 1.0)))
    om, ps = _angles(sig)
    e_a, e_p, e_f = (np.asarray(x, np.float64) for x in deviation_samples(area, point, jnp.asarray(points),
                                                                            jnp.asarray(om), jnp.asarray(ps)))
    absdev = np.abs(e_a - e_p) / e_f[:, None, None]
    rel = np.asarray(relative_deviation(e_a, e_p, e_f[:, None, None]))
    near = int(np.argmin(d))
    return {"worst_of_facing": float(absdev.max()),
            "worst_relative_60deg": float(np.abs(rel[:, :, om <= np.radians(60.0) + 1e-9]).max()),
            "axis_relative": float(rel[near, 0, 0]),
            "r_over_d": float(_radius(area) / d.min())}


def line_deviation_map(area, point, centre, half_extent: float, num_positions: int = 25, num_angles: int = 46,
                       omegas=None):
    """The deviation chart of one light: δ (:func:`relative_deviation`) over ω × positions on
    the line from the light through ``centre``, ±``half_extent`` about it (near to far), at the
    azimuth of largest |δ|.  ``omegas`` (radians) default: :func:`_angles`.  Returns
    (ω in degrees (W,), R/d (Pn,), δ (Pn, W))."""
    p = np.asarray(point.position, np.float64)
    u = _unit(np.asarray(centre) - p)
    t = np.linspace(-half_extent, half_extent, num_positions)
    pts = np.asarray(centre) + t[:, None] * u
    d = np.linalg.norm(pts - p, axis=-1)
    sig = float(np.arcsin(min(_radius(area) / d.min(), 1.0)))
    om, ps = _angles(sig, num_angles)
    om = om if omegas is None else np.asarray(omegas, np.float64)
    e_a, e_p, e_f = (np.asarray(x, np.float64) for x in deviation_samples(area, point, jnp.asarray(pts),
                                                                            jnp.asarray(om), jnp.asarray(ps)))
    rel = np.asarray(relative_deviation(e_a, e_p, e_f[:, None, None]))
    pick = np.argmax(np.abs(rel), axis=1)  # (Pn, W) azimuth index
    worst = np.take_along_axis(rel, pick[:, None, :], axis=1)[:, 0, :]
    return np.degrees(om), _radius(area) / d, worst


def horizon_omegas(sigma: float, num: int = 41):
    """ω over [π/2 - 2σ, π/2 + 2σ]: the zoom on a sphere light's horizon band."""
    s = min(2.0 * sigma, 0.5 * np.pi)
    return np.linspace(0.5 * np.pi - s, 0.5 * np.pi + s, num)


def sphere_horizon_irradiance(sigma):
    """Snyder's I_sub at ω = π/2 over sin²σ: (σ - sin σ cos σ)/(π sin²σ) — the sphere light's
    irradiance on a surface whose normal is perpendicular to the light, over the on-axis
    irradiance (Snyder's G at ω = π/2, where γ = π/2 - σ and H = 0; docs/model.md, Lights:
    sphere lights)."""
    s = np.sin(sigma)
    return (sigma - s * np.cos(sigma)) / (np.pi * s * s)


def disc_axis_deviation(r_over_d):
    """δ of a disc light on its axis, facing it: E = I0/(R² + d²) against the point's I0/d²,
    so δ = -(R/d)²/(1 + (R/d)²)."""
    q = np.asarray(r_over_d, np.float64) ** 2
    return -q / (1.0 + q)


# --------------------------------------------------------------------------- fit error


def object_camera(rig: RigConfig):
    """Pinhole camera looking at the object: ``camera.size``², principal point at the centre,
    fx such that the object's silhouette radius is 40 % of the image (unless given)."""
    from .camera import PinholeCamera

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
    from .reflectance import Material
    from .render import SceneParams, render
    from .synthetic import sphere_depth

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
    from .synthetic import sphere_depth

    n = rig.camera.size
    surf = sphere_depth(object_camera(rig), n, n, center=(0.0, 0.0, rig.object.distance), radius=rig.object.radius)
    return float(np.median(np.asarray(surf.depth)[np.asarray(surf.mask, bool)]))


def rig_fit_scene(rig: RigConfig, data_lights: list, model_lights: list | None = None, rendered=None):
    """The synthetic fit of a rig: the sphere rendered under ``data_lights``
    (:func:`render_rig_sphere`, or ``rendered`` from an earlier call) as a
    :class:`~sfs_jax.scene.Scene` whose lights are ``model_lights`` (default: the naive point
    lights, :func:`naive_point_light`; one class), and the fit's config: the lights held fixed,
    depth and albedo free, Lambert, L2, ``analysis.solver`` / ``max_steps``, from the near-light
    least-squares start at :func:`stated_median_depth` (the rig's stated geometry, a config
    figure; the rendered depth map stays truth, for the metrics).  Returns (scene, config)."""
    from .config import config_from_dict
    from .scene import Scene, Truth

    surf, cam, images, s = rendered if rendered is not None else render_rig_sphere(rig, data_lights)
    model = [naive_point_light(l) for l in data_lights] if model_lights is None else model_lights
    if len({type(m) for m in model}) != 1:
        raise ValueError("the fitted light model must be of one light class")
    stacked = L.stack([_scaled(m, s) for m in model])
    a = rig.analysis
    cfg = config_from_dict({"model": {"light": "data", "reflectance": "lambert"},
                            "fit": {"solver": a.solver, "max_steps": a.max_steps, "multigrid": 0,
                                    "init_depth": stated_median_depth(rig)},
                            "loss": {"data": "l2"}}, "rig analysis")
    truth = Truth(depth=surf.depth.astype(np.float32), normals=surf.normals.astype(np.float32),
                  albedo=np.full(surf.mask.shape, a.albedo, np.float32))
    scene = Scene(images=images, mask=surf.mask, camera=cam, lights=stacked, truth=truth, name="rig_sphere").validate()
    return scene, cfg


def point_fit_error(rig: RigConfig, data_lights: list, model_lights: list | None = None, rendered=None) -> dict:
    """Mean normal error (degrees) of the fit of :func:`rig_fit_scene` (by default: the sphere
    rendered under the rig's area lights, fitted with their naive point lights).

    The error is measured against the normals of the true depth map as the model discretises
    them (``model_mean_angular_error_deg``), so a perfect light model gives ~0 (the fit's own
    convergence floor) and the rest is the cost of the light model.  Returns the error, its
    median, the error against the analytic normals, LM steps and the fit's times."""
    from .fit import fit_scene

    scene, cfg = rig_fit_scene(rig, data_lights, model_lights, rendered)
    res = fit_scene(scene, cfg, log=None)
    m = res.metrics
    return {"mean_deg": m["model_mean_angular_error_deg"], "median_deg": m["model_median_angular_error_deg"],
            "mean_vs_analytic_deg": m["mean_angular_error_deg"],
            "steps": int(sum(r.steps for r in res.stages)), "fit_s": res.timing["fit_s"],
            "compile_s": res.timing["compile_s"], "total_s": res.timing["total_s"]}


# --------------------------------------------------------------------------- effective point light


def _effective_from(y, base: L.PointLight, scale, a_scale):
    """The point light of parameters y: P = P0 + scale·offset, I = I0·exp(log_i),
    att = (a_scale·a², 0, 1) (the constant term of the graphics attenuation), exponent e²."""
    z = jnp.zeros_like(y["a"])
    fall = L.PowerFalloff(base.falloff.axis, y["e"] ** 2, base.falloff.cos_cutoff, base.falloff.softness)
    return L.PointLight(base.position + scale * y["offset"], base.intensity * jnp.exp(y["log_i"]),
                        jnp.stack([a_scale * y["a"] ** 2, z, z + 1.0]), fall)


def _mismatch(y, args):
    e_a, X, n, e_f, base, scale, a_scale = args
    p = _effective_from(y, base, scale, a_scale)
    return (p.irradiance(X, n) - e_a) / e_f


@eqx.filter_jit
def _fit_effective(y0, args, max_steps: int = 200):
    import optimistix as optx

    solver = optx.LevenbergMarquardt(rtol=1e-7, atol=1e-9)
    sol = optx.least_squares(_mismatch, solver, y0, args=args, max_steps=max_steps, throw=False)
    return sol.value, sol.stats["num_steps"]


def effective_point_light(area, points) -> tuple[L.PointLight, dict]:
    """The point light that best mimics ``area`` over the working-volume ``points`` (P, 3):

        min over (ΔP, I, a, e) of Σ_{X, n} [(E_eff(X, n) - E_area(X, n)) / E_area,facing(X)]²

    with E_eff = I · max(-l·S, 0)^e · max(n·l, 0) / (a + r²) a point light at P0 + ΔP (the
    graphics attenuation, docs/model.md, Lights: attenuation; a ≈ R² reproduces a disc's
    on-axis I0/(R² + d²)), over normals n facing the light (ω from 0 to π/2 + σ, 8 azimuths,
    :func:`deviation_samples`), residuals relative to the area light's facing irradiance at X
    so every position weighs alike and the horizon stays bounded.  optimistix Levenberg–Marquardt on the 6 parameters
    (ΔP scaled by the light's distance, log I, √a, √e), started from the naive point light
    with a = R².  Returns the light and {rms, max} of the mismatch for the naive and the
    effective light (fractions of the facing irradiance)."""
    naive = naive_point_light(area)
    c = np.mean(points, 0)
    dist = float(np.linalg.norm(np.asarray(naive.position) - c))
    d = np.linalg.norm(np.asarray(naive.position) - points, axis=-1)
    R = _radius(area)
    sig = float(np.arcsin(min(R / d.min(), 1.0)))
    om, ps = _angles(sig, 16)
    X = jnp.asarray(points, jnp.float32)
    l = safe_normalize(naive.position - X)
    n = normals_at_angle(l[:, None, None, :], jnp.asarray(om)[None, None, :], jnp.asarray(ps)[None, :, None])
    Xb = jnp.broadcast_to(X[:, None, None, :], n.shape)
    e_a = area.irradiance(Xb, n)
    e_f = area.irradiance(X, l)[:, None, None]
    e0 = float(naive.falloff.exponent)
    y0 = {"offset": jnp.zeros(3, jnp.float32), "log_i": jnp.zeros((), jnp.float32),
          "a": jnp.asarray(R / dist, jnp.float32), "e": jnp.asarray(max(math.sqrt(e0), 0.1), jnp.float32)}
    args = (e_a, Xb, n, e_f, naive, jnp.asarray(dist, jnp.float32), jnp.asarray(dist * dist, jnp.float32))
    r_naive = np.asarray((naive.irradiance(Xb, n) - e_a) / e_f)
    if R == 0:
        return naive, {"naive_rms": 0.0, "naive_max": 0.0, "effective_rms": 0.0, "effective_max": 0.0, "steps": 0}
    y, steps = _fit_effective(y0, args)
    r_eff = np.asarray(_mismatch(y, args))
    eff = _effective_from(y, naive, dist, dist * dist)
    info = {"naive_rms": float(np.sqrt(np.mean(r_naive**2))), "naive_max": float(np.abs(r_naive).max()),
            "effective_rms": float(np.sqrt(np.mean(r_eff**2))), "effective_max": float(np.abs(r_eff).max()),
            "steps": int(steps)}
    if not np.all(np.isfinite(r_eff)) or info["effective_rms"] > info["naive_rms"]:
        info["note"] = "the fit did not improve on the naive point light; the naive light is kept"
        info["effective_rms"], info["effective_max"] = info["naive_rms"], info["naive_max"]
        return naive, info
    # a real PointLight (constructor checks) with the fitted values
    eff = L.PointLight(np.asarray(eff.position), float(eff.intensity), np.asarray(eff.attenuation),
                       L.PowerFalloff(np.asarray(naive.falloff.axis), float(eff.falloff.exponent)))
    return eff, info


def effective_light_entry(area, eff: L.PointLight, info: dict) -> dict:
    """One light of ``effective_lights.json``: the light-file keys of :mod:`sfs_jax.io.folder`
    (position, intensity, attenuation, axis, falloff) plus the area light it stands for and the
    remaining mismatch."""
    return {"position": np.asarray(eff.position).tolist(), "intensity": float(eff.intensity),
            "attenuation": np.asarray(eff.attenuation).tolist(), "axis": np.asarray(eff.falloff.axis).tolist(),
            "falloff": float(eff.falloff.exponent),
            "area_light": {"type": _kind(area), "position": np.asarray(area.position).tolist(), "radius": _radius(area),
                           "intensity": float(area.intensity)},
            "offset": (np.asarray(eff.position) - np.asarray(area.position)).tolist(),
            "mismatch": info}


# --------------------------------------------------------------------------- the analysis


def _machine() -> dict:
    from .outputs import _machine as m

    return m()


def analyse_rig(rig: RigConfig, log=print) -> dict:
    """Deviation summary per light, effective point lights, and the point-model (and, for
    contrast, area-model and effective-point-model) fit errors of the rig; see the module
    docstring.  Returns the report (JSON-ready apart from the ``_lights`` and ``_effective``
    entries that :func:`write_rig_outputs` consumes); ``point_ok`` is the point-model fit error
    below ``analysis.tolerance_deg``, the criterion of :func:`verdict`."""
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
        per_light.append({"index": i, "type": _kind(area), "radius": _radius(area),
                          "distance": float(np.linalg.norm(np.asarray(area.position) - centre)), **dev,
                          "effective_rms": info["effective_rms"], "naive_rms": info["naive_rms"]})
    t_dev = time.perf_counter() - t0
    if log:
        log(f"deviation and effective lights of {len(lights)} lights in {t_dev:.1f} s; fitting a "
            f"{rig.camera.size}x{rig.camera.size} sphere ...")
    rendered = render_rig_sphere(rig, lights)
    fits = {"point": point_fit_error(rig, lights, rendered=rendered)}
    classes = {type(l) for l in lights}
    any_area = any(_radius(l) > 0 for l in lights)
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
        "machine": _machine(),
        "_lights": lights,
        "_effective": entries,
    }
    report["point_ok"] = bool(fits["point"]["mean_deg"] < rig.analysis.tolerance_deg)
    report["verdict"] = verdict(report)
    return report


def verdict(report: dict) -> str:
    """One sentence: is the point approximation accurate enough for this rig, and if not, what
    to use instead."""
    tol = report["tolerance_deg"]
    dev = 100.0 * report["worst_deviation_of_facing"]
    err = report["fit"]["point"]["mean_deg"]
    if err < tol:
        return (f"A point light is accurate enough here: worst irradiance deviation {dev:.2g}% of the facing "
                f"irradiance, point-model fit error {err:.2f}° (< {tol:g}°).")
    kinds = sorted({r["type"] for r in report["lights"] if r["type"] != "point"})
    fits = report["fit"]
    eff = fits.get("effective_point", {}).get("mean_deg")
    area = fits.get("area", {}).get("mean_deg")
    alt = []
    if eff is not None and eff < tol:
        alt.append(f"the effective point lights of effective_lights.json (fit error {eff:.2f}°)")
    if area is not None:
        alt.append(f"model.light: {'/'.join(kinds)} (area-model fit error {area:.2f}°)")
    elif not alt:
        alt.append(f"model.light: {'/'.join(kinds)}" if len(kinds) == 1 else
                   f"area-light models ({'/'.join(kinds)}; the fitter takes one light class, so fit them apart)")
    return (f"A point light is not accurate enough here: point-model fit error {err:.2f}° (≥ {tol:g}°), worst "
            f"irradiance deviation {dev:.2g}% of the facing irradiance; use " + " or ".join(alt) + " instead.")


def format_table(report: dict) -> str:
    """The short table ``sfs-jax rig`` prints: one row per light, then the fit errors."""
    rows = ["light  type    R/d     worst dev   rel dev ω≤60°  effective-point mismatch (rms, naive → effective)"]
    for r in report["lights"]:
        rows.append(f"{r['index']:5d}  {r['type']:<6}  {r['r_over_d']:.4f}  {100 * r['worst_of_facing']:8.3f}%  "
                    f"{100 * r['worst_relative_60deg']:10.3f}%    {100 * r['naive_rms']:.3f}% → {100 * r['effective_rms']:.3f}%")
    for name, f in report["fit"].items():
        if "mean_deg" in f:
            rows.append(f"{name + '-model fit':<24} mean normal error {f['mean_deg']:.3f}° (median {f['median_deg']:.3f}°, "
                        f"{f['steps']} LM steps, fit {f['fit_s']:.2f} s, compile {f['compile_s']:.1f} s)")
        else:
            rows.append(f"{name + '-model fit':<24} skipped: {f['skipped']}")
    return "\n".join(rows)


# --------------------------------------------------------------------------- chart and files


def plot_deviation(path, panels: list, title: str = "", ncols: int = 2):
    """Deviation chart: δ (%) over ω (degrees) × R/d, one panel per entry of ``panels``
    [(title, ω_deg (W,), r_over_d (Pn,), δ (Pn, W))] in rows of ``ncols``; symmetric-log colours
    (±100 % clipped, linear within ±0.01 %), the point light's horizon ω = 90° dashed, ±1 %
    contours, log R/d where it spans a decade."""
    import textwrap

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import SymLogNorm
    from matplotlib.figure import Figure

    nrows = -(-len(panels) // ncols)
    ncols = min(ncols, len(panels))
    fig = Figure(figsize=(4.6 * ncols + 1.2, 3.6 * nrows + (0.6 if title else 0.0)), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False)).ravel()
    norm = SymLogNorm(linthresh=0.01, vmin=-100.0, vmax=100.0, base=10)
    im = None
    for ax, (label, om, rd, dev) in zip(axes, panels):
        order = np.argsort(rd)
        v = np.clip(100.0 * dev[order], -100.0, 100.0)
        im = ax.pcolormesh(om, rd[order], v, cmap="RdBu_r", norm=norm, shading="nearest")
        if np.nanmin(v) < -1.0 < np.nanmax(v) or np.nanmin(v) < 1.0 < np.nanmax(v):
            cs = ax.contour(om, rd[order], v, levels=[-1.0, 1.0], colors="k", linewidths=0.7)
            ax.clabel(cs, fmt="%g%%", fontsize=7)
        if om.min() <= 90.0 <= om.max():
            ax.axvline(90.0, color="k", ls="--", lw=0.8)
        ax.set_xlabel("angle ω between normal and light direction (deg)", fontsize=8)
        ax.set_ylabel("R/d (light radius / distance)", fontsize=8)
        if rd.max() / max(rd.min(), 1e-12) > 5:
            ax.set_yscale("log")
        ax.tick_params(labelsize=7)
        ax.set_title(label, fontsize=8)
    for ax in axes[len(panels):]:
        ax.set_visible(False)
    cb = fig.colorbar(im, ax=list(axes[:len(panels)]), shrink=0.9)
    cb.set_label("δ = (E_area − E_point)/E_point (%)\nbeyond ω = 90°: (E_area − E_point)/E_facing", fontsize=8)
    if title:
        fig.suptitle("\n".join(textwrap.wrap(title, 110)), fontsize=8)
    fig.savefig(path, format="png")


def _distinct_panels(lights: list, centre, radius: float) -> list:
    """Two chart panels (all normals; the horizon band zoomed) per distinct (class, R/ρ,
    distance/ρ, emitter tilt) light — a ring's lights are alike, so it gets one pair; at most
    three lights."""
    seen, panels = [], []
    for i, area in enumerate(lights):
        if _radius(area) == 0:
            continue
        p = np.asarray(area.position, np.float64)
        dist = float(np.linalg.norm(p - centre))
        tilt = float(np.dot(_unit(centre - p), _unit(np.asarray(getattr(area, "axis", centre - p), np.float64))))
        key = (_kind(area), round(_radius(area) / radius, 4), round(dist / radius, 4), round(tilt, 4))
        if key in seen:
            continue
        seen.append(key)
        naive = naive_point_light(area)
        name = f"light {i} ({_kind(area)}, R = {_radius(area):g}, d = {dist:.4g})"
        om, rd, dev = line_deviation_map(area, naive, centre, radius)
        panels.append((f"{name}: positions across the object", om, rd, dev))
        sig = float(np.arcsin(min(_radius(area) / (dist - radius), 1.0)))
        om, rd, dev = line_deviation_map(area, naive, centre, radius, omegas=horizon_omegas(sig))
        panels.append((f"{name}: the horizon band, zoomed", om, rd, dev))
        if len(panels) == 6:
            break
    return panels


def write_rig_outputs(report: dict, out_dir, overwrite: bool = False) -> Path:
    """``rig_report.json``, ``deviation.png`` and ``effective_lights.json`` into ``out_dir``,
    atomically (:func:`sfs_jax.outputs.atomic_output_dir`)."""
    from .outputs import _write_json, atomic_output_dir

    rig = report["rig"]
    centre = np.array([0.0, 0.0, rig["object"]["distance"]])
    clean = {k: v for k, v in report.items() if not k.startswith("_")}
    with atomic_output_dir(out_dir, overwrite) as d:
        _write_json(d / "rig_report.json", clean)
        _write_json(d / "effective_lights.json", {
            "frame": "opencv camera frame: x right, y down, z forward; lengths in scene units",
            "note": "point lights that best mimic each area light over the object's working volume; the 'lights' "
                    "entries use the light-file keys of sfs_jax.io.folder (att = a + b r + c r^2, falloff exponent "
                    "of max(-l.S, 0)^e about axis S)",
            "lights": report["_effective"]})
        panels = _distinct_panels(report["_lights"], centre, rig["object"]["radius"])
        if not panels:  # a rig of point lights: nothing deviates; say so on the chart
            from matplotlib.backends.backend_agg import FigureCanvasAgg
            from matplotlib.figure import Figure

            fig = Figure(figsize=(5, 2), dpi=100)
            FigureCanvasAgg(fig)
            fig.text(0.5, 0.5, "all lights are point lights: no deviation", ha="center", va="center")
            fig.savefig(d / "deviation.png", format="png")
        else:
            plot_deviation(d / "deviation.png", panels, report["verdict"])
    return Path(out_dir)
