"""Fuzzing the forward model with hypothesis: random finite, extreme-but-in-range parameters
into every light model, the reflectance lobes and the energy give finite values and finite
gradients (float32, the fitter's default).  The geometry is drawn to include the hard places:
points at the light (exactly, and 1e-30 to 1e-6 away), normals perpendicular to the direction
to the light and along it, zero-length vectors where a model accepts them, distances up to
1e4, shininess up to 1e3.  Each model is jitted once (fixed shapes) and its inputs fuzzed;
examples are derandomized (the same every run) and bounded, so CI's share stays small."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from sfs_jax.config import config_from_dict
from sfs_jax.energy import energy, to_raw
from sfs_jax.fitting.problem import build_problem
from sfs_jax.fitting.start import truth_start
from sfs_jax.losses import geman_mcclure_residual, smoothness_residuals, switched_residual
from sfs_jax.model.lights import (
    BeamFalloff,
    DirectionalLight,
    DiscLight,
    HemisphereLight,
    PointLight,
    PolygonLight,
    PowerFalloff,
    SHLight,
    SphereLight,
    hemisphere_cosine,
    rotate_z_to,
    sh_project_cap,
    sphere_cap_irradiance,
)
from sfs_jax.model.reflectance import Material, blinn_phong_lobe, phong_lobe, shade_pixel
from sfs_jax.synthetic import make_scene

B = 8  # points per example (a fixed shape: one compile per model)
FUZZ = settings(
    derandomize=True, deadline=None, max_examples=40, suppress_health_check=[HealthCheck.too_slow], database=None
)

# --------------------------------------------------------------------------- strategies


def special(*values):
    """Some of ``values``, as the float32 numbers nearest them."""
    return st.sampled_from([float(np.float32(v)) for v in values])


def f32(lo, hi):
    """float32 numbers in [lo, hi] (bounds rounded inwards to float32)."""
    lo32, hi32 = np.float32(lo), np.float32(hi)
    lo32 = lo32 if lo32 >= lo else np.nextafter(lo32, np.float32(np.inf))
    hi32 = hi32 if hi32 <= hi else np.nextafter(hi32, np.float32(-np.inf))
    return st.floats(float(lo32), float(hi32), allow_nan=False, allow_infinity=False, width=32)


coord = f32(-1e3, 1e3)
vec = st.tuples(coord, coord, coord).map(lambda v: np.asarray(v, np.float64))
positive = special(0.0, 1e-6, 1e-3, 1.0, 1e3, 1e6) | f32(0.0, 1e6)


@st.composite
def unit(draw, allow_zero=False):
    """A unit vector (float64), sometimes an axis exactly (±x̂, ±ŷ, ±ẑ), or zero if allowed."""
    choice = draw(st.sampled_from(["random", "axis"] + (["zero"] if allow_zero else [])))
    if choice == "zero":
        return np.zeros(3)
    if choice == "axis":
        v = np.zeros(3)
        v[draw(st.integers(0, 2))] = draw(special(-1.0, 1.0))
        return v
    v = draw(st.tuples(f32(-1, 1), f32(-1, 1), f32(-1, 1)).filter(lambda t: np.linalg.norm(t) > 1e-3))
    return np.asarray(v) / np.linalg.norm(v)


MAGNITUDES = np.array([0.0, 1e-30, 1e-12, 1e-6, 1e-3, 1.0, 10.0, 1e3, 1e4])
NORMAL_MODES = ("random", "along", "against", "perpendicular", "zero")


def _units(v):
    """Rows of ``v`` (…, 3) normalised; rows shorter than 1e-3 become ẑ."""
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.where(norm > 1e-3, v / np.where(norm > 1e-3, norm, 1.0), [0.0, 0.0, 1.0])


@st.composite
def geometry(draw, anchors):
    """B points and normals around the ``anchors`` (a light's position, vertices, ...): each
    point at an anchor plus an offset of magnitude 0 to 1e4, its normal random, along the
    direction to the anchor, against it, perpendicular to it or zero (few draws: vectorised)."""
    anchors = np.asarray(anchors, np.float64)
    which = draw(arrays(np.int64, (B,), elements=st.integers(0, len(anchors) - 1)))
    mag = MAGNITUDES[draw(arrays(np.int64, (B,), elements=st.integers(0, len(MAGNITUDES) - 1)))]
    mode = draw(arrays(np.int64, (B,), elements=st.integers(0, len(NORMAL_MODES) - 1)))
    d, w = (_units(draw(arrays(np.float64, (B, 3), elements=st.floats(-1, 1)))) for _ in range(2))
    X = anchors[which] + mag[:, None] * d
    to = anchors[which] - X
    ln = np.linalg.norm(to, axis=-1, keepdims=True)
    l = np.where(ln > 0, to / np.where(ln > 0, ln, 1.0), d)
    perp = _units(np.cross(l, w))
    n = np.select([mode[:, None] == i for i in range(len(NORMAL_MODES))], [w, l, -l, perp, np.zeros_like(w)])
    return X.astype(np.float32), n.astype(np.float32)


def attenuations():
    return st.tuples(positive, positive, positive).map(lambda t: t if sum(t) > 0 else (0.0, 0.0, 1.0))


# --------------------------------------------------------------------------- checks


def _finite(tree) -> bool:
    return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(tree))


def _light_outputs(light, X, n):
    l, e = light.specular_source(X)
    return light.irradiance(X, n), l, e


def _summed(light, X, n):
    E, l, e = _light_outputs(light, X, n)
    return jnp.sum(E) + jnp.sum(l) + jnp.sum(e)


def checked(make):
    """A jitted (outputs, gradients) of the light ``make(params)`` at points X, normals n: the
    gradient of the outputs' sum with respect to every parameter, point and normal."""

    @jax.jit
    def run(params, X, n):
        f = lambda p, x, nn: _summed(make(p), x, nn)
        return _light_outputs(make(params), X, n), jax.grad(f, argnums=(0, 1, 2))(params, X, n)

    def check(params, X, n):
        params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), params)
        out, grads = run(params, jnp.asarray(X), jnp.asarray(n))
        assert _finite(out), (params, X, n, out)
        assert _finite(grads), (params, X, n, grads)

    return check


# --------------------------------------------------------------------------- lights

_directional = checked(lambda p: DirectionalLight(p["direction"], p["intensity"]))


@FUZZ
@given(direction=unit(allow_zero=True), intensity=positive, data=st.data())
def test_directional_light_is_finite(direction, intensity, data):
    X, n = data.draw(geometry([np.zeros(3)]))
    _directional({"direction": direction, "intensity": intensity}, X, n)


_point = checked(lambda p: PointLight(p["position"], p["intensity"], p["attenuation"]))


@FUZZ
@given(position=vec, intensity=positive, att=attenuations(), data=st.data())
def test_point_light_is_finite(position, intensity, att, data):
    X, n = data.draw(geometry([position]))
    _point({"position": position, "intensity": intensity, "attenuation": att}, X, n)


def _power(p):
    falloff = PowerFalloff(p["axis"], p["exponent"], p["cos_cutoff"], p["softness"])
    return PointLight(p["position"], p["intensity"], p["attenuation"], falloff)


_spot = checked(_power)


@FUZZ
@given(
    position=vec,
    axis=unit(),
    exponent=special(0.0, 1e-3, 0.5, 1.0, 1e3) | f32(0.0, 1e3),
    cos_cutoff=special(-1.0, 0.0, 0.999) | f32(-1.0, 0.999),
    softness=special(1e-4, 0.02, 2.0) | f32(1e-4, 2.0),
    intensity=positive,
    att=attenuations(),
    data=st.data(),
)
def test_spot_light_power_falloff_is_finite(position, axis, exponent, cos_cutoff, softness, intensity, att, data):
    X, n = data.draw(geometry([position]))
    p = {"position": position, "axis": axis, "exponent": exponent, "cos_cutoff": cos_cutoff, "softness": softness}
    _spot({**p, "intensity": intensity, "attenuation": att}, X, n)


def _beam(profile):
    def make(p):
        falloff = BeamFalloff(p["axis"], p["beam"], p["cutoff"], profile, p["corner"])
        return PointLight(p["position"], p["intensity"], falloff=falloff)

    return checked(make)


_beams = {profile: _beam(profile) for profile in ("mitsuba", "pbrt")}


@FUZZ
@given(
    profile=st.sampled_from(sorted(_beams)),
    position=vec,
    axis=unit(),
    beam=special(0.0, 1.0, 3.0) | f32(0.0, 3.0),
    gap=special(1e-3, 0.1, np.pi) | f32(1e-3, np.pi),
    corner=special(1e-3, 0.5) | f32(1e-3, 0.5),
    intensity=positive,
    data=st.data(),
)
def test_spot_light_beam_falloff_is_finite(profile, position, axis, beam, gap, corner, intensity, data):
    X, n = data.draw(geometry([position]))
    cutoff = min(beam + gap, np.pi)
    p = {"position": position, "axis": axis, "beam": beam, "cutoff": cutoff, "corner": corner * (cutoff - beam)}
    _beams[profile]({**p, "intensity": intensity}, X, n)


_sphere = checked(
    lambda p: SphereLight(
        p["position"], p["radius"], p["intensity"], p["attenuation"], PowerFalloff(p["axis"], p["exponent"])
    )
)


@FUZZ
@given(
    position=vec,
    radius=special(0.0, 1e-6, 1e-3, 1.0, 1e2) | f32(0.0, 1e2),
    intensity=positive,
    att=attenuations(),
    axis=unit(),
    exponent=special(0.0, 1.0) | f32(0.0, 1e3),
    data=st.data(),
)
def test_sphere_light_is_finite(position, radius, intensity, att, axis, exponent, data):
    """Also points inside the light and on its surface (offsets around the radius); exponent 0
    is the isotropic light."""
    X, n = data.draw(geometry([position]))
    p = {"position": position, "radius": radius, "intensity": intensity, "attenuation": att}
    _sphere({**p, "axis": axis, "exponent": exponent}, X, n)


@FUZZ
@given(cos_omega=f32(-1.0, 1.0) | special(-1.0, 0.0, 1.0), sin_sigma=f32(0.0, 1.0), seam=st.booleans())
def test_sphere_cap_second_derivatives_are_finite(cos_omega, sin_sigma, seam):
    """The cap's values, gradients and Hessians (the LM fitter's Gauss–Newton and the docs'
    claim: first and second derivatives finite everywhere, also on the seams |cos ω| = sin σ)."""
    c = np.float32(np.sign(cos_omega) * sin_sigma) if seam else np.float32(cos_omega)
    out = _cap(jnp.float32(c), jnp.float32(sin_sigma))
    assert _finite(out), (c, sin_sigma, out)


@jax.jit
def _cap(c, ss):
    f = lambda a, b: sphere_cap_irradiance(a, b) + hemisphere_cosine(a)
    return f(c, ss), jax.grad(f, (0, 1))(c, ss), jax.hessian(f, (0, 1))(c, ss)


_disc = checked(lambda p: DiscLight(p["position"], p["axis"], p["radius"], p["intensity"]))


@FUZZ
@given(
    position=vec,
    axis=unit(),
    radius=special(0.0, 1e-6, 1.0, 1e2) | f32(0.0, 1e2),
    intensity=positive,
    data=st.data(),
)
def test_disc_light_is_finite(position, axis, radius, intensity, data):
    """Also the disc facing the camera (axis -ẑ, where Rot(ẑ→S) is the half-turn)."""
    X, n = data.draw(geometry([position]))
    _disc({"position": position, "axis": axis, "radius": radius, "intensity": intensity}, X, n)


_polygon = checked(lambda p: PolygonLight(p["vertices"], p["radiance"]))


@FUZZ
@given(
    centre=vec,
    axis=unit(),
    half=st.tuples(f32(1e-3, 1e2), f32(1e-3, 1e2)),
    turn=f32(0.0, 2 * np.pi),
    radiance=positive,
    data=st.data(),
)
def test_polygon_light_is_finite(centre, axis, half, turn, radiance, data):
    """A rectangle (planar, convex, counter-clockwise about its emission ``axis``); points at
    its vertices, its centre and on its plane too."""
    corners = np.array([[-1.0, -1, 0], [1.0, -1, 0], [1.0, 1, 0], [-1.0, 1, 0]]) * [half[0], half[1], 0.0]
    c, s = np.cos(turn), np.sin(turn)
    corners = corners @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1.0]])
    vertices = centre + np.asarray(rotate_z_to(jnp.asarray(axis), jnp.asarray(corners)), np.float64)
    X, n = data.draw(geometry([centre, *vertices]))
    _polygon({"vertices": vertices, "radiance": radiance}, X, n)


_hemisphere = checked(lambda p: HemisphereLight(p["up"], p["intensity"], p["mix"]))
_sh = checked(lambda p: SHLight(sh_project_cap(p["direction"], p["sigma"], p["radiance"])))


@FUZZ
@given(
    up=unit(),
    intensity=positive,
    mix=special(0.0, 1.0) | f32(0.0, 1.0),
    direction=unit(),
    sigma=special(0.0, np.pi / 2, np.pi) | f32(0.0, np.pi),
    data=st.data(),
)
def test_environment_lights_are_finite(up, intensity, mix, direction, sigma, data):
    """The hemisphere (constant, cosine and mixed skies) and spherical-harmonic lighting (a cap of
    any size, projected)."""
    X, n = data.draw(geometry([np.zeros(3)]))
    _hemisphere({"up": up, "intensity": intensity, "mix": mix}, X, n)
    _sh({"direction": direction, "sigma": sigma, "radiance": np.full(3, intensity)}, X, n)


# --------------------------------------------------------------------------- reflectance


@jax.jit
def _shade(n, l, v, shininess, specular, albedo, e):
    def f(n, l, v, shininess, specular, albedo, e):
        lobes = blinn_phong_lobe(n, l, v, shininess), phong_lobe(n, l, v, shininess)
        images = [
            shade_pixel(Material(albedo, specular, shininess, 0.01, 0.0, lobe), n, v, e, l, e, 1.5)
            for lobe in ("blinn_phong", "phong")
        ]
        return lobes, images

    summed = lambda *a: sum(jnp.sum(x) for x in jax.tree.leaves(f(*a)))
    return f(n, l, v, shininess, specular, albedo, e), jax.grad(summed, range(7))(
        n, l, v, shininess, specular, albedo, e
    )


SHADING_MODES = ("random", "opposite", "perpendicular", "half", "mirror", "same")


@st.composite
def shading_geometry(draw):
    """Unit n, l, v (B, 3) with the hard cases: l = -v (no half vector), n ⟂ l, n = h (the
    lobe's peak), v the mirror direction, v = l."""
    n, l, v = (_units(draw(arrays(np.float64, (B, 3), elements=st.floats(-1, 1)))) for _ in range(3))
    mode = draw(arrays(np.int64, (B, 1), elements=st.integers(0, len(SHADING_MODES) - 1)))
    perp = _units(np.cross(l, n))
    half = _units(l + v)
    mirror = 2 * np.sum(n * l, -1, keepdims=True) * n - l
    n = np.select([mode == 2, mode == 3], [perp, half], n)
    v = np.select([mode == 1, mode == 4, mode == 5], [-l, mirror, l], v)
    return tuple(a.astype(np.float32) for a in (n, l, v))


@FUZZ
@given(
    geo=shading_geometry(),
    shininess=special(0.0, 1e-3, 0.5, 1.0, 100.0, 1e3) | f32(0.0, 1e3),
    specular=f32(0.0, 1e3),
    albedo=f32(0.0, 1e3),
    e=arrays(np.float32, (B,), elements=special(0.0, 1e-30, 1.0, 1e20) | f32(0.0, 1e6)),
)
def test_reflectance_lobes_are_finite(geo, shininess, specular, albedo, e):
    n, l, v = geo
    out, grads = _shade(*(jnp.asarray(a) for a in (n, l, v, np.float32(shininess), specular, albedo, e)))
    assert _finite(out) and _finite(grads), (n, l, v, shininess, out, grads)


# --------------------------------------------------------------------------- energy


@jax.jit
def _robust(x, eta):
    """The Geman–McClure residual at η, and the switched form at (1/η, 1/η) and at L2 (0, 1)."""

    def f(x, eta):
        return (
            geman_mcclure_residual(x, eta),
            switched_residual(x, 1.0 / eta, 1.0 / eta),
            switched_residual(x, 0.0, 1.0),
        )

    grads = jax.grad(lambda a, b: sum(jnp.sum(r) for r in f(a, b)), (0, 1))(x, eta)
    return f(x, eta), grads


@FUZZ
@given(
    x=arrays(np.float32, (B,), elements=special(0.0, 1e-30, -1e30, 1e30, 3e38) | f32(-1e30, 1e30)),
    eta=special(1e-6, 1e-3, 1.0, 1e6) | f32(1e-6, 1e6),
)
def test_robust_residuals_are_finite(x, eta):
    (gm, switched, l2), grads = _robust(jnp.asarray(x), jnp.float32(eta))
    assert _finite((gm, switched, l2)) and _finite(grads), (x, eta, gm, switched, grads)
    assert bool(jnp.all(gm == switched)), (gm, switched)
    assert bool(jnp.all(l2 == x))


@pytest.fixture(scope="module")
def problem():
    """A small fit problem: an 8² sphere under three point lights, Blinn–Phong, with depth,
    albedo, specular, shininess and light positions free (priors on, robust data term)."""
    raw = {
        "data": {"size": 8, "num_lights": 3, "reflectance": "blinn_phong"},
        "model": {"reflectance": "blinn_phong"},
        "fit": {"init": "truth"},
        "loss": {"lambda_albedo": 0.1, "eta": 0.05},
    }
    cfg = config_from_dict(raw)
    scene = make_scene("sphere", size=8, num_lights=3, reflectance="blinn_phong")
    template = truth_start(scene, cfg)
    names = ("depth", "albedo", "specular", "shininess", "light_position")
    prob = build_problem(scene, cfg, template, names)
    return prob, to_raw(template, names)


_energy_and_grad = eqx.filter_jit(lambda free, prob: (energy(free, prob), jax.grad(energy)(free, prob)))


@FUZZ
@given(data=st.data())
def test_energy_and_its_gradient_are_finite(problem, data):
    """Random raw variables (depth from e^-3 to e^3 of the start, albedo from e^-10 to e^10,
    shininess up to 1e3, lights anywhere within 1e2).  Not yet: a light within ~1e-7 of a
    surface point (the float32 gradient overflows to NaN in the chain; see issue 21's report)."""
    prob, raw = problem
    shape = raw["albedo"].shape
    free = {
        "depth": data.draw(arrays(np.float32, shape, elements=f32(-3.0, 3.0))),
        "albedo": data.draw(arrays(np.float32, shape, elements=f32(-10.0, 10.0))),
        "specular": data.draw(arrays(np.float32, np.shape(raw["specular"]), elements=f32(-20.0, 20.0))),
        "shininess": np.float32(data.draw(f32(-5.0, float(np.log(1e3))))),
        "light_position": data.draw(arrays(np.float32, raw["light_position"].shape, elements=f32(-1e2, 1e2))),
    }
    free = {k: jnp.asarray(v) for k, v in free.items()}
    value, grad = _energy_and_grad(free, prob)
    assert _finite(value) and _finite(grad), (free, value, grad)


@jax.jit
def _smooth(field, mask, right, down, lam, eta):
    f = lambda a: sum(jnp.sum(r * r) for r in smoothness_residuals(a, mask, (right, down), lam, eta))
    return f(field), jax.grad(f)(field)


@FUZZ
@given(
    field=arrays(np.float32, (4, 4), elements=f32(-1e15, 1e15)),
    mask=arrays(np.bool_, (4, 4)),
    dist=arrays(np.float32, (2, 4, 4), elements=special(np.inf, 1e-6) | f32(1e-6, 1e3)),
    lam=f32(0.0, 1e3),
    eta=f32(1e-6, 1e3),
)
def test_smoothness_prior_is_finite(field, mask, dist, lam, eta):
    """The robust smoothness prior: neighbour distances infinite outside the mask, tiny inside."""
    out = _smooth(*(jnp.asarray(a) for a in (field, mask, dist[0], dist[1], lam, eta)))
    assert _finite(out), (field, mask, dist, out)


# --------------------------------------------------------------------------- regressions: what the fuzzing found


def _grads_finite(f, *args) -> bool:
    """f's value and its gradient in every argument finite (jitted, as a fit runs them)."""
    return _finite(jax.jit(lambda *a: (f(*a), jax.grad(f, argnums=tuple(range(len(a))))(*a)))(*args))


def test_point_light_gradient_at_the_light_is_finite_in_float32():
    """A point exactly at a point light: att = r² was floored at 1e-20 by ``maximum``, whose
    derivative multiplied I0/att² = ∞ (1e40 overflows float32) by 0: NaN (found for the
    attenuation coefficients and the position)."""
    X = jnp.array([[-444.83072, 0.0, -2.0768372e-08], [1.0, 2.0, 3.0]], jnp.float32)
    n = jnp.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0]], jnp.float32)
    f = lambda p, att, x: _summed(PointLight(p, 835148.3, att), x, n)
    assert _grads_finite(f, X[0], jnp.array([0.0, 0.0, 187799.83]), X)
    # just above the floor the derivative, 2·I0/r³, is finite too
    f_near = lambda p, x: _summed(PointLight(p, 1e6, jnp.array([0.0, 0.0, 1e6])), x, n)
    assert _grads_finite(f_near, X[0], X[0] + jnp.array([1e-12, 0.0, 0.0]))


VERTEX_CASE = [  # a fuzzed rectangle 80 × 15 about 818 from the camera, seen edge-on (float32)
    [-76.14962005615234, -788.5284423828125, 7.297640800476074],
    [82.0379638671875, -819.2760009765625, -0.2686239182949066],
    [76.14962005615234, -847.84033203125, -7.297640800476074],
    [-82.0379638671875, -817.0927734375, 0.2686239182949066],
]


def test_area_lights_at_their_own_points_are_finite_in_float32():
    """The polygon's far-field factor at (float32's rounding of) its centroid, and the disc's at
    its centre: r² is floored as ``attenuation`` floors it (``max(r², 1e-20)`` gave NaN)."""
    V = jnp.array(VERTEX_CASE, jnp.float32)
    X = jnp.array([[0.0, -818.184387, 0.0]], jnp.float32)
    n = jnp.zeros((1, 3), jnp.float32)
    assert _grads_finite(lambda v, x: _summed(PolygonLight(v, 36999.0), x, n), V, X)
    assert _grads_finite(lambda p, x: _summed(DiscLight(p, [0, 0, -1.0], 0.5, 3.0), x, n), X[0], X)


def test_polygon_edge_from_a_point_at_a_vertex_is_finite():
    """X 4.8e-7 from a vertex (the float32 rounding of a 1e-6 offset): the horizon edge from the
    exit point to an entry point at that vertex took the small-angle series with d ≈ 1e-13, and
    the series' s2/d² had the derivative s2/d⁴ = 0/0 (fixed: the edge's vectors are normalised)."""
    V = jnp.array(VERTEX_CASE, jnp.float32)
    X = jnp.array([[-76.14962005615234, -788.5284423828125, 7.297640323638916]], jnp.float32)
    n = jnp.array([[0.36089709401130676, 0.9275972247123718, 0.09652288258075714]], jnp.float32)
    assert _grads_finite(lambda v, x, nn: jnp.sum(PolygonLight(v, 36999.0).irradiance(x, nn)), V, X, n)


def test_polygon_with_two_vertices_on_the_horizon_is_finite():
    """X at a vertex, the normal in the polygon's plane but for a 4e-36 component: the next
    vertex is 7e-34 below the horizon, and the clip parameter's derivative d0/(d0 - d1)² was 0/0
    (fixed: |d0 - d1| floored at 1e-15)."""
    V = jnp.array(
        [
            [1.1920929e-07, -356.59113, 81.136497],
            [1.1920929e-07, -356.59113, -81.132637],
            [1.1920929e-07, -244.97499, -81.132637],
            [1.1920929e-07, -244.97499, 81.136497],
        ],
        jnp.float32,
    )
    n = jnp.array([[0.70710677, 0.70710677, -4.2902068e-36]], jnp.float32)
    assert _grads_finite(lambda v, x, nn: jnp.sum(PolygonLight(v, 1.0).irradiance(x, nn)), V, V[2:3], n)


def test_sphere_cap_of_a_vanishing_light_on_the_horizon_is_finite():
    """sin σ = 1.2e-38 (float32's smallest normal) at cos ω = 0, inside the band |cos ω| < sin σ:
    the band's derivatives divide by sin⁴σ, which underflowed (NaN).  Below sin σ = 1e-9 the
    band is left to the outer branches."""
    out = _cap(jnp.float32(0.0), jnp.float32(1.1754943508222875e-38))
    assert _finite(out), out
    # above the threshold the band is still used: a sphere light of sin σ = 1e-6 on the horizon
    assert 0.0 < float(sphere_cap_irradiance(jnp.float32(0.0), jnp.float32(1e-6))) < 1e-6
