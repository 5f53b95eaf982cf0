"""Point lights that stand for area lights: the naive point light (the R = 0 member of an area
light's family) and the effective point light fitted to an area light over a working volume.

A sphere light's naive point light has the same centre, intensity and falloff; a disc light's
is the point at its centre with the emitter cosine as its falloff, f = max(-l·S, 0), which is
the disc's far field (docs/model.md, Lights: point limit of an area light).  The effective
point light (:func:`effective_point_light`) moves the point, rescales it and adds the constant
term of the graphics attenuation a + r² and an emission exponent so that it mimics the area
light at the positions of a working volume (``sfs-jax rig``, :mod:`sfs_jax.apps.rig`).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .._math import safe_normalize
from .area import DiscLight
from .falloff import Isotropic, PowerFalloff
from .point import PointLight
from .sphere import SphereLight

__all__ = [
    "naive_point_light",
    "area_radius",
    "normals_at_angle",
    "normal_angles",
    "effective_point_light",
]


def naive_point_light(light) -> PointLight:
    """The R = 0 member of an area light's family: a sphere light's centre with its intensity and
    falloff; a disc's centre with the emitter cosine max(-l·S, 0) as falloff (its far field,
    :class:`~sfs_jax.model.lights.DiscLight`).  Always a :class:`PointLight` with a
    :class:`PowerFalloff`, so the point lights of any rig stack into one module."""
    if isinstance(light, DiscLight):
        return PointLight(light.position, light.intensity, falloff=PowerFalloff(light.axis, 1.0))
    if isinstance(light, (SphereLight, PointLight)):
        fall = light.falloff
        if isinstance(fall, Isotropic):
            fall = PowerFalloff(jnp.array([0.0, 0.0, 1.0]), 0.0)
        return PointLight(light.position, light.intensity, light.attenuation, fall)
    raise TypeError(f"no point-light counterpart for {type(light).__name__}")


def area_radius(light) -> float:
    """R of a sphere or disc light; 0 for a point light."""
    return float(getattr(light, "radius", 0.0))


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


def normal_angles(sigma_max: float, num: int = 46, band: int = 24):
    """Normal angles ω and 8 azimuths ψ: ``num`` angles evenly over [0, π/2] plus ``band``
    across the horizon band [π/2 - σ, π/2 + σ] (+5 %), where a sphere light's deviation lives
    (it is only ~2σ wide, so an even grid would step over it)."""
    s = min(1.05 * sigma_max + 1e-4, 0.5 * np.pi)
    om = np.unique(
        np.concatenate([np.linspace(0.0, 0.5 * np.pi, num), np.linspace(0.5 * np.pi - s, 0.5 * np.pi + s, band)])
    )
    return om, np.linspace(0.0, 2 * np.pi, 8, endpoint=False)


def _effective_from(y, base: PointLight, scale, a_scale):
    """The point light of parameters y: P = P0 + scale·offset, I = I0·exp(log_i),
    att = (a_scale·a², 0, 1) (the constant term of the graphics attenuation), exponent e²."""
    z = jnp.zeros_like(y["a"])
    fall = PowerFalloff(base.falloff.axis, y["e"] ** 2, base.falloff.cos_cutoff, base.falloff.softness)
    return PointLight(
        base.position + scale * y["offset"],
        base.intensity * jnp.exp(y["log_i"]),
        jnp.stack([a_scale * y["a"] ** 2, z, z + 1.0]),
        fall,
    )


def _mismatch(y, args):
    e_a, X, n, e_f, base, scale, a_scale = args
    p = _effective_from(y, base, scale, a_scale)
    return (p.irradiance(X, n) - e_a) / e_f


@eqx.filter_jit
def _fit_effective(y0, args, max_steps: int = 200):
    solver = optx.LevenbergMarquardt(rtol=1e-7, atol=1e-9)
    sol = optx.least_squares(_mismatch, solver, y0, args=args, max_steps=max_steps, throw=False)
    return sol.value, sol.stats["num_steps"]


def effective_point_light(area, points) -> tuple[PointLight, dict]:
    """The point light that best mimics ``area`` over the working-volume ``points`` (P, 3):

        min over (ΔP, I, a, e) of Σ_{X, n} [(E_eff(X, n) - E_area(X, n)) / E_area,facing(X)]²

    with E_eff = I · max(-l·S, 0)^e · max(n·l, 0) / (a + r²) a point light at P0 + ΔP (the
    graphics attenuation, docs/model.md, Lights: attenuation; a ≈ R² reproduces a disc's
    on-axis I0/(R² + d²)), over normals n facing the light (ω from 0 to π/2 + σ, 8 azimuths,
    :func:`normal_angles`), residuals relative to the area light's facing irradiance at X so every position weighs
    alike and the horizon stays bounded.  optimistix Levenberg–Marquardt on the 6 parameters
    (ΔP scaled by the light's distance, log I, √a, √e), started from the naive point light
    with a = R².  Returns the light and {rms, max} of the mismatch for the naive and the
    effective light (fractions of the facing irradiance)."""
    naive = naive_point_light(area)
    c = np.mean(points, 0)
    dist = float(np.linalg.norm(np.asarray(naive.position) - c))
    d = np.linalg.norm(np.asarray(naive.position) - points, axis=-1)
    R = area_radius(area)
    sig = float(np.arcsin(min(R / d.min(), 1.0)))
    om, ps = normal_angles(sig, 16)
    X = jnp.asarray(points, jnp.float32)
    l = safe_normalize(naive.position - X)
    n = normals_at_angle(l[:, None, None, :], jnp.asarray(om)[None, None, :], jnp.asarray(ps)[None, :, None])
    Xb = jnp.broadcast_to(X[:, None, None, :], n.shape)
    e_a = area.irradiance(Xb, n)
    e_f = area.irradiance(X, l)[:, None, None]
    e0 = float(naive.falloff.exponent)
    y0 = {
        "offset": jnp.zeros(3, jnp.float32),
        "log_i": jnp.zeros((), jnp.float32),
        "a": jnp.asarray(R / dist, jnp.float32),
        "e": jnp.asarray(max(math.sqrt(e0), 0.1), jnp.float32),
    }
    args = (e_a, Xb, n, e_f, naive, jnp.asarray(dist, jnp.float32), jnp.asarray(dist * dist, jnp.float32))
    r_naive = np.asarray((naive.irradiance(Xb, n) - e_a) / e_f)
    if R == 0:
        return naive, {"naive_rms": 0.0, "naive_max": 0.0, "effective_rms": 0.0, "effective_max": 0.0, "steps": 0}
    y, steps = _fit_effective(y0, args)
    r_eff = np.asarray(_mismatch(y, args))
    eff = _effective_from(y, naive, dist, dist * dist)
    info = {
        "naive_rms": float(np.sqrt(np.mean(r_naive**2))),
        "naive_max": float(np.abs(r_naive).max()),
        "effective_rms": float(np.sqrt(np.mean(r_eff**2))),
        "effective_max": float(np.abs(r_eff).max()),
        "steps": int(steps),
    }
    if not np.all(np.isfinite(r_eff)) or info["effective_rms"] > info["naive_rms"]:
        info["note"] = "the fit did not improve on the naive point light; the naive light is kept"
        info["effective_rms"], info["effective_max"] = info["naive_rms"], info["naive_max"]
        return naive, info
    # a real PointLight (constructor checks) with the fitted values
    eff = PointLight(
        np.asarray(eff.position),
        float(eff.intensity),
        np.asarray(eff.attenuation),
        PowerFalloff(np.asarray(naive.falloff.axis), float(eff.falloff.exponent)),
    )
    return eff, info
