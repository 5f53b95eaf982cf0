"""Flat area lights: the disc by ring quadrature and the polygon by Lambert's formula, and the
point limit of an area light (docs/model.md, "Lights")."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ...errors import InputError
from .._math import divisor_floor, dot, safe_norm, safe_normalize, safe_sqrt
from .base import Light, as_float, attenuation, concrete, require, to_light
from .falloff import PowerFalloff
from .point import PointLight


def _r2(r):
    """r², floored as :func:`~.base.attenuation` floors it (at a point on the light the float32
    gradient is then 0, not 0·∞ = NaN, as it was with max(r², 1e-20))."""
    return attenuation(r, jnp.asarray([0.0, 0.0, 1.0], jnp.result_type(r)))


def rotate_z_to(axis, v):
    """Rodrigues' rotation taking ẑ to the unit ``axis`` S, applied to v (..., 3).

    R v = c v + u × v + u (u·v)/(1 + c) with u = ẑ × S, c = ẑ·S (the axis-angle form with the
    angle's sine and cosine folded in).  At S = -ẑ, where the rotation axis is undefined, the
    half-turn about x is used."""
    c = axis[..., 2]
    u = jnp.stack([-axis[..., 1], axis[..., 0], jnp.zeros_like(c)], -1)
    ok = 1.0 + c > 1e-6
    inv = jnp.where(ok, 1.0 / jnp.where(ok, 1.0 + c, 1.0), 0.0)
    turned = c[..., None] * v + jnp.cross(u, v) + u * (dot(u, v, keepdims=True) * inv[..., None])
    flipped = v * jnp.array([1.0, -1.0, -1.0], v.dtype)
    return jnp.where(ok[..., None], turned, flipped)


def disc_samples(rings: int, segments: int):
    """Quadrature on the unit disc: points (J, 3) in the xy-plane and weights (J,) summing to 1.

    Gauss–Legendre in u = ρ² (the ring average of a smooth function is smooth in ρ²) times
    the uniform rule in θ, so each weight is the sample's share of the disc's area."""
    x, w = np.polynomial.legendre.leggauss(rings)
    u, wu = (x + 1) / 2, w / 2  # on [0, 1], weights sum to 1
    rho = np.sqrt(u)
    theta = 2 * np.pi * (np.arange(segments) + 0.5) / segments
    pts = np.stack([np.outer(rho, np.cos(theta)), np.outer(rho, np.sin(theta)), np.zeros((rings, segments))], -1)
    wts = np.outer(wu, np.full(segments, 1.0 / segments))
    return pts.reshape(-1, 3), wts.reshape(-1)


class DiscLight(Light):
    """A flat Lambertian disc of radius R at P facing S, by ring quadrature (docs/model.md,
    Lights: disc lights):

        E = I0 Σ_j w_j · max(-l_j·S, 0) · max(n·l_j, 0) / r_j²,

    each sample Q_j = P + R·Rot(ẑ→S)(ρ_j cos θ_j, ρ_j sin θ_j, 0) a point light weighted by its
    share w_j of the disc's area (Σ w_j = 1) and by the emitter cosine; l_j, r_j point from X
    to Q_j.  Normalisation: ``intensity`` I0 is the radiant intensity along the axis, so in the
    far field (R/r → 0) E → I0 max(-l·S, 0) max(n·l, 0)/r², a point light with the emitter
    cosine as its falloff; the radiance is L = I0/(π R²) (on the axis at distance d, facing
    the disc, E = I0/(R² + d²) exactly).  ``rings`` Gauss–Legendre nodes in ρ² times
    ``segments`` azimuths (see :func:`disc_samples`); the frame Rot(ẑ→S) is singular only at
    S = -ẑ (a disc facing the camera), where the azimuths jump by the quadrature error.
    """

    position: Float[Array, "... 3"]
    axis: Float[Array, "... 3"]
    radius: Float[Array, "..."]
    intensity: Float[Array, "..."]
    rings: int = eqx.field(static=True, default=8)
    segments: int = eqx.field(static=True, default=16)

    def __init__(self, position, axis, radius, intensity=1.0, rings=8, segments=16):
        self.position = as_float(position)
        self.axis = safe_normalize(as_float(axis))
        self.radius = as_float(radius)
        self.intensity = as_float(intensity)
        if int(rings) != rings or rings < 1 or int(segments) != segments or segments < 1:
            raise InputError(f"DiscLight rings and segments must be positive integers, got {rings}, {segments}")
        self.rings, self.segments = int(rings), int(segments)
        require(safe_norm(as_float(axis)) > 0, "DiscLight axis must be a non-zero vector")
        require(self.radius >= 0, f"DiscLight radius must be >= 0, got {concrete(self.radius)}")

    def sample_points(self):
        """Sample positions (J, 3) and area weights (J,)."""
        pts, wts = disc_samples(self.rings, self.segments)
        axis = safe_normalize(self.axis)
        q = self.position + self.radius * rotate_z_to(axis, jnp.asarray(pts, self.axis.dtype))
        return q, jnp.asarray(wts, self.axis.dtype)

    def specular_source(self, points):
        l, r = to_light(self.position, points)
        emit = jnp.maximum(-dot(l, safe_normalize(self.axis)), 0.0)
        return l, self.intensity * emit / _r2(r)

    def irradiance(self, points, normals):
        q, w = self.sample_points()
        axis = safe_normalize(self.axis)
        l, r = to_light(q, points[..., None, :])  # (..., J, 3), (..., J)
        emit = jnp.maximum(-dot(l, axis), 0.0)
        cos_n = jnp.maximum(dot(normals[..., None, :], l), 0.0)
        return self.intensity * jnp.sum(w * emit * cos_n / _r2(r), -1)


# --------------------------------------------------------------------------- polygon light


def _edge_term(a, b, n):
    """Θ (Γ·n) for one edge seen from X: a, b = V_i - X, V_{i+1} - X; Γ = unit (b × a).

    Θ Γ = atan2(|b×a|, a·b) (b×a)/|b×a|, with atan(x)/x by its series at small angles and zero
    for a degenerate edge (a or b = 0), so values and gradients stay finite.  Θ Γ depends on
    the directions of a and b only, so they are normalised first: with a and b both short
    (X at a vertex, where the horizon clip makes the edge a point), s2/d² of lengths near 1e-13
    took the series branch and its derivative s2/d⁴ underflowed to 0/0 (NaN) in float32."""
    a, b = safe_normalize(a), safe_normalize(b)
    cr = jnp.cross(b, a)
    s2 = dot(cr, cr)
    d = dot(a, b)
    ncr = dot(n, cr)
    small = (d > 0) & (s2 < 1e-6 * d * d)  # angle below 1e-3
    ds = jnp.where(small, d, 1.0)
    x2 = s2 / (ds * ds)
    series = ncr / ds * (1.0 - x2 / 3.0 + x2 * x2 / 5.0)
    # a or b zero, or the edge through X (a, b opposite within sin θ = 1e-12, where Γ is undefined;
    # the derivative of atan2(s, d)/s, ~1/s³, would overflow float32 below that)
    degenerate = (s2 <= 1e-24) & ~small
    s = safe_sqrt(jnp.where(small | degenerate, 1.0, s2))
    exact = ncr * jnp.arctan2(s, jnp.where(small | degenerate, 1.0, d)) / s
    return jnp.where(small, series, jnp.where(degenerate, 0.0, exact))


def lambert_polygon(vertices, points, normals):
    """Lambert's formula for a convex polygon clipped to the horizon of X (docs/model.md,
    Lights: polygon lights):

        I_poly = (1/2π) Σ_i Θ_i (Γ_i · n),

    Θ_i the angle between V_i - X and V_{i+1} - X, Γ_i the unit normal of (V_{i+1}-X) × (V_i-X).
    Sign convention: positive when X sees the vertices counter-clockwise, i.e. when X is on the
    side the right-hand normal (V_2 - V_1) × (V_3 - V_1) points to; negative from behind.

    Clipping (Sutherland–Hodgman against the plane n·(V - X) = 0, keeping n·(V - X) ≥ 0): edge
    i keeps its parameter interval where it is above the plane, [0, 1], [0, t*] or [t*, 1]
    with t* = d_i/(d_i - d_{i+1}) (an empty edge collapses to a point), and one horizon edge
    joins the exit point to the entry point: M + 1 edges, a fixed count, so it jits.  The
    kept part moves continuously as a vertex crosses the plane, so it is differentiable and
    exact when a vertex lies on it.  ``vertices`` (M, 3); returns (...,).
    """
    v = vertices
    rel = v - points[..., None, :]  # (..., M, 3)
    nxt = jnp.roll(rel, -1, axis=-2)
    d0 = dot(rel, normals[..., None, :])
    d1 = jnp.roll(d0, -1, axis=-1)
    in0, in1 = d0 >= 0, d1 >= 0
    exits, enters = in0 & ~in1, ~in0 & in1
    cross = exits | enters
    # a crossing's |d0 - d1| = |d0| + |d1| is floored at 1e-15 (float32; 1e-12 in float64): with
    # both ends on the horizon it was as small as 1e-34, and t's derivative d0/(d0 - d1)² 0/0
    floor = divisor_floor(d0)
    gap = jnp.where(jnp.abs(d0 - d1) > floor, d0 - d1, jnp.where(in0, floor, -floor))
    t = d0 / jnp.where(cross, gap, 1.0)
    t = jnp.where(cross, t, 0.0)
    t_start = jnp.where(in0, 0.0, jnp.where(enters, t, 0.0))
    t_end = jnp.where(in1, 1.0, jnp.where(exits, t, 0.0))
    a = rel + t_start[..., None] * (nxt - rel)
    b = rel + t_end[..., None] * (nxt - rel)
    n = normals[..., None, :]
    total = jnp.sum(_edge_term(a, b, n), -1)
    hit = rel + t[..., None] * (nxt - rel)
    exit_pt = jnp.sum(jnp.where(exits[..., None], hit, 0.0), -2)
    entry_pt = jnp.sum(jnp.where(enters[..., None], hit, 0.0), -2)
    total = total + _edge_term(exit_pt, entry_pt, normals)
    return total / (2 * jnp.pi)


def polygon_area_normal(vertices):
    """Newell's vector Σ V_i × V_{i+1} / 2: the area times the unit right-hand normal."""
    return 0.5 * jnp.sum(jnp.cross(vertices, jnp.roll(vertices, -1, axis=-2)), -2)


class PolygonLight(Light):
    """A planar convex polygon emitting uniform radiance L from its front (Lambert's formula;
    docs/model.md, Lights: polygon lights): E = π L max(I_poly, 0), see :func:`lambert_polygon`.

    ``vertices`` (M, 3), M ≥ 3, counter-clockwise seen from the lit side (the right-hand normal
    (V_2 - V_1) × (V_3 - V_1) is the emission direction); points behind it get 0.
    ``specular_source`` points to the centroid with the far-field factor
    E' = L A max(-l·N, 0)/r² (A the area, N the unit emission normal): a point light of
    intensity L·A with the emitter cosine.
    """

    vertices: Float[Array, "... m 3"]
    radiance: Float[Array, "..."]

    def __init__(self, vertices, radiance=1.0):
        self.vertices = as_float(vertices)
        self.radiance = as_float(radiance)
        if self.vertices.ndim != 2 or self.vertices.shape[-1] != 3 or self.vertices.shape[0] < 3:
            raise InputError(f"PolygonLight vertices must have shape (M, 3) with M >= 3, got {self.vertices.shape}")
        require(
            safe_norm(polygon_area_normal(self.vertices)) > 0,
            "PolygonLight vertices span no area (collinear or repeated)",
        )

    def irradiance(self, points, normals):
        return jnp.pi * self.radiance * jnp.maximum(lambert_polygon(self.vertices, points, normals), 0.0)

    def specular_source(self, points):
        an = polygon_area_normal(self.vertices)
        centroid = jnp.mean(self.vertices, -2)
        l, r = to_light(centroid, points)
        emit = jnp.maximum(-dot(l, safe_normalize(an)), 0.0)
        return l, self.radiance * safe_norm(an) * emit / _r2(r)


def area_point_limit(lights):
    """The point light a flat area light becomes far away (R/r → 0): at the disc's centre
    (the polygon's centroid) with the emitter's cosine as its falloff (a power falloff of
    exponent 1 about the emission normal) and the radiant intensity along it — I0 for a disc,
    L·A for a polygon of area A.  What both lights' ``specular_source`` already uses."""
    if isinstance(lights, DiscLight):
        position, axis, intensity = lights.position, lights.axis, lights.intensity
    elif isinstance(lights, PolygonLight):
        an = polygon_area_normal(lights.vertices)
        position, axis = jnp.mean(lights.vertices, -2), safe_normalize(an)
        intensity = lights.radiance * safe_norm(an)
    else:
        raise TypeError(f"area_point_limit takes disc or polygon lights, not {type(lights).__name__}")
    ones = jnp.ones(jnp.shape(intensity), jnp.result_type(intensity))
    falloff = PowerFalloff(axis, ones, -ones, 0.02 * ones)
    return PointLight(
        position, intensity, jnp.broadcast_to(jnp.asarray([0.0, 0.0, 1.0], ones.dtype), jnp.shape(position)), falloff
    )
