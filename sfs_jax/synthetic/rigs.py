"""Synthetic light rigs: K lights of one kind on a ring around the optical axis, aimed at the object."""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..model.lights import DirectionalLight, DiscLight, PointLight, PowerFalloff, SphereLight, stack
from .surfaces import OBJECT_DEPTH

__all__ = ["LIGHT_KINDS", "ring_positions", "ring_rig"]


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


LIGHT_KINDS = ("point", "spot", "directional", "sphere", "disc")


def ring_positions(
    num_lights: int, distance: float, polar_deg: float, target=(0.0, 0.0, OBJECT_DEPTH), azimuth0_deg: float = 0.0
):
    """Positions (K, 3) on a ring around the optical axis, ``distance`` from ``target`` at polar
    angle a from the axis pointing back to the camera:
        P_k = target + distance · (sin a cos φ_k, -sin a sin φ_k, -cos a),  φ_k = φ0 + 360°·k/K
    (φ = 0: image right, φ = 90°: image up, as in the Mitsuba oracle data)."""
    a = np.radians(polar_deg)
    phi = np.radians(azimuth0_deg + 360.0 * np.arange(num_lights) / num_lights)
    offs = np.stack([np.sin(a) * np.cos(phi), -np.sin(a) * np.sin(phi), -np.cos(a) * np.ones_like(phi)], -1)
    return np.asarray(target, np.float64) + distance * offs


def ring_rig(
    num_lights: int = 8,
    distance: float = 5.0,
    polar_deg: float = 40.0,
    target=(0.0, 0.0, OBJECT_DEPTH),
    kind: str = "point",
    radius: float = 0.0,
    axis=None,
    intensity: float | None = None,
    spot_exponent: float = 4.0,
    azimuth0_deg: float = 0.0,
):
    """K lights of one ``kind`` on a ring (:func:`ring_positions`), stacked into one module.

    kind: ``'point'``; ``'spot'`` (a point light with the LED lobe max(-l·S, 0)^e,
    e = ``spot_exponent``); ``'directional'`` (towards each ring position); ``'sphere'``
    (spherical area light of ``radius``); ``'disc'`` (flat disc of ``radius`` facing S).
    ``axis`` S (3,) or (K, 3): the spot/disc axis, default pointing from each light at ``target``.
    ``intensity`` default: distance² for lights at a position (so E ≈ cos ω at the target), 1 for
    directional lights.
    """
    if kind not in LIGHT_KINDS:
        raise InputError(f"light kind must be one of {LIGHT_KINDS}, got {kind!r}")
    if num_lights < 1:
        raise InputError(f"num_lights must be >= 1, got {num_lights}")
    if kind in ("sphere", "disc") and not radius > 0:
        raise InputError(f"light_radius must be > 0 for {kind!r} lights (got {radius}); use kind='point' for R = 0")
    pos = ring_positions(num_lights, distance, polar_deg, target, azimuth0_deg)
    tgt = np.asarray(target, np.float64)
    axes = _unit(tgt - pos) if axis is None else np.broadcast_to(_unit(np.asarray(axis, np.float64)), pos.shape)
    if kind == "directional":
        inten = 1.0 if intensity is None else intensity
        return stack([DirectionalLight(_unit(p - tgt), inten) for p in pos])
    inten = float(distance) ** 2 if intensity is None else intensity
    if kind == "point":
        lights = [PointLight(p, inten) for p in pos]
    elif kind == "spot":
        lights = [PointLight(p, inten, falloff=PowerFalloff(s, spot_exponent)) for p, s in zip(pos, axes)]
    elif kind == "sphere":
        lights = [SphereLight(position=p, radius=radius, intensity=inten) for p in pos]
    else:
        lights = [DiscLight(position=p, axis=s, radius=radius, intensity=inten) for p, s in zip(pos, axes)]
    return stack(lights)
