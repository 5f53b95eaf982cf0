"""A rig's lights against their point lights: the lights as :mod:`sfs_jax.model.lights` modules, the
irradiance deviation (E_area - E_point)/E_point over normals and positions of the working
volume, its summaries and chart data, and the closed forms it is checked against.

Snyder's closed form says a sphere light *is* its point light while the whole sphere is above
the horizon (ω ≤ π/2 - σ, σ = asin(R/d)): the deviation is exactly zero there and lives only in
the band around the horizon (:func:`sphere_horizon_irradiance` at ω = π/2); a disc deviates
everywhere, by -(R/d)²/(1 + (R/d)²) on its axis (:func:`disc_axis_deviation`).  The point
lights themselves (naive and effective) are library material: :mod:`sfs_jax.model.lights.effective`.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ...model import lights as L
from ...model._math import safe_normalize
from ...model.lights.effective import area_radius, normal_angles, normals_at_angle
from ...synthetic import ring_positions
from .schema import RigConfig

__all__ = [
    "unit",
    "rig_lights",
    "light_kind",
    "working_volume",
    "relative_deviation",
    "deviation_samples",
    "deviation_summary",
    "line_deviation_map",
    "horizon_omegas",
    "sphere_horizon_irradiance",
    "disc_axis_deviation",
]


# --------------------------------------------------------------------------- lights of a rig


def unit(v) -> np.ndarray:
    """``v`` (float64) over its length."""
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


def rig_lights(rig: RigConfig) -> list:
    """The rig's lights as :mod:`sfs_jax.model.lights` modules (one per light, unstacked).

    Defaults: intensity = squared distance from the light to the object centre (E ≈ 1 there,
    facing the light); axis = towards the object centre; falloff exponent 0 (isotropic)."""
    centre = np.array([0.0, 0.0, rig.object.distance])
    if rig.ring is not None:
        r = rig.ring
        pos = ring_positions(r.num_lights, r.distance, r.polar_deg, (0.0, 0.0, rig.object.distance), r.azimuth0_deg)
        specs = [
            dict(type=r.type, position=p, radius=r.radius, intensity=r.intensity, axis=None, falloff=r.falloff)
            for p in pos
        ]
    else:
        specs = [l.model_dump() for l in rig.lights]
    out = []
    for s in specs:
        p = np.asarray(s["position"], np.float64)
        axis = unit(centre - p) if s["axis"] is None else unit(s["axis"])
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


def light_kind(light) -> str:
    """The rig file's ``type`` of a light module: sphere, disc or point."""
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


def deviation_summary(area, point, points) -> dict:
    """Worst deviations of ``area`` from ``point`` over the working-volume ``points``:

    * ``worst_of_facing``: max |E_area - E_point| / E_facing over all normals (ω up to
      π/2 + σ), the bounded measure (the verdict's "worst irradiance deviation");
    * ``worst_relative_60deg``: max |δ| = |E_area - E_point|/E_point over ω ≤ 60° (where the
      relative form is well conditioned);
    * ``axis_relative``: δ at the volume point nearest the light, facing it (ω = 0);
    * ``r_over_d``: the largest R/d over the samples (d from the light's centre)."""
    d = np.linalg.norm(np.asarray(point.position) - points, axis=-1)
    sig = float(np.arcsin(min(area_radius(area) / d.min(), 1.0)))
    om, ps = normal_angles(sig)
    e_a, e_p, e_f = (
        np.asarray(x, np.float64)
        for x in deviation_samples(area, point, jnp.asarray(points), jnp.asarray(om), jnp.asarray(ps))
    )
    absdev = np.abs(e_a - e_p) / e_f[:, None, None]
    rel = np.asarray(relative_deviation(e_a, e_p, e_f[:, None, None]))
    near = int(np.argmin(d))
    return {
        "worst_of_facing": float(absdev.max()),
        "worst_relative_60deg": float(np.abs(rel[:, :, om <= np.radians(60.0) + 1e-9]).max()),
        "axis_relative": float(rel[near, 0, 0]),
        "r_over_d": float(area_radius(area) / d.min()),
    }


def line_deviation_map(
    area, point, centre, half_extent: float, num_positions: int = 25, num_angles: int = 46, omegas=None
):
    """The deviation chart of one light: δ (:func:`relative_deviation`) over ω × positions on
    the line from the light through ``centre``, ±``half_extent`` about it (near to far), at the
    azimuth of largest |δ|.  ``omegas`` (radians) default:
    :func:`~sfs_jax.model.lights.effective.normal_angles`.  Returns (ω in degrees (W,), R/d (Pn,),
    δ (Pn, W))."""
    p = np.asarray(point.position, np.float64)
    u = unit(np.asarray(centre) - p)
    t = np.linspace(-half_extent, half_extent, num_positions)
    pts = np.asarray(centre) + t[:, None] * u
    d = np.linalg.norm(pts - p, axis=-1)
    sig = float(np.arcsin(min(area_radius(area) / d.min(), 1.0)))
    om, ps = normal_angles(sig, num_angles)
    om = om if omegas is None else np.asarray(omegas, np.float64)
    e_a, e_p, e_f = (
        np.asarray(x, np.float64)
        for x in deviation_samples(area, point, jnp.asarray(pts), jnp.asarray(om), jnp.asarray(ps))
    )
    rel = np.asarray(relative_deviation(e_a, e_p, e_f[:, None, None]))
    pick = np.argmax(np.abs(rel), axis=1)  # (Pn, W) azimuth index
    worst = np.take_along_axis(rel, pick[:, None, :], axis=1)[:, 0, :]
    return np.degrees(om), area_radius(area) / d, worst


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
