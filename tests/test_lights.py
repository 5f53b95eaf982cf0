"""Light models (docs/model.md, Lights): closed forms against literal transcriptions, Monte Carlo and
deterministic quadrature; gradients (check_grads, orders 1 and 2, fwd and rev, float64) near every
seam and finite exactly on it; dense NaN/Inf sweeps in float32 and float64; stacking and vmap."""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy import integrate

from sfs_jax import lights as L
from sfs_jax.model.lights import (
    BeamFalloff,
    DiscLight,
    HemisphereLight,
    PointLight,
    PolygonLight,
    PowerFalloff,
    SHLight,
    SphereLight,
    hemisphere_constant,
    hemisphere_cosine,
    sh_irradiance,
    sh_project_cap,
    small_cap_irradiance,
    sphere_cap_irradiance,
    stack,
)

PI = math.pi
cap = jax.jit(sphere_cap_irradiance)
small_cap = jax.jit(small_cap_irradiance)


@eqx.filter_jit
def irr(light, X, n):
    return light.irradiance(X, n)


def grads2(f, *args, eps=1e-6, **kw):
    """check_grads, orders 1 and 2, fwd and rev.  Float64 with a 1e-6 finite-difference step:
    the points tested sit 1e-3 or more from the seams, where slopes grow like 1/sqrt(distance),
    and the FD truncation error of the default 1e-4 step would exceed the 1e-5 tolerance."""
    check_grads(jax.jit(f), args, order=2, modes=("fwd", "rev"), eps=eps, **kw)


def all_finite(*xs):
    return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(xs))


def tilt(omega):
    """Unit vector at angle ω from +z in the xz-plane."""
    return np.array([np.sin(omega), 0.0, np.cos(omega)])


# --------------------------------------------------------------------------- references


def snyder_design(omega, sigma):
    """Snyder's I_sub(ω, σ) transcribed literally (four ranges, G, H, γ; docs/model.md, Lights:
    sphere lights), NumPy float64."""
    c, s, cs, ss = np.cos(omega), np.sin(omega), np.cos(sigma), np.sin(sigma)
    if omega <= PI / 2 - sigma:
        return c * ss**2
    if omega >= PI / 2 + sigma:
        return 0.0
    g = np.arcsin(min(cs / s, 1.0))
    G = -2 * s * cs * np.cos(g) + PI / 2 - g + np.sin(g) * np.cos(g)
    H = c * (np.cos(g) * np.sqrt(max(ss**2 - np.cos(g) ** 2, 0.0)) + ss**2 * np.arcsin(min(np.cos(g) / ss, 1.0)))
    return (PI * c * ss**2 + G - H) / PI if omega <= PI / 2 else (G + H) / PI


def cap_quadrature(omega, sigma):
    """I_sub by deterministic quadrature: rings of polar angle θ' about the cap centre, each
    ring's horizon-clipped cosine integral in closed form, ∫ max(a - b cos φ, 0) dφ."""

    def ring(tp):
        a, b = np.cos(tp) * np.cos(omega), np.sin(tp) * np.sin(omega)
        if a >= abs(b):
            inner = 2 * PI * a
        elif a <= -abs(b):
            inner = 0.0
        else:
            p0 = np.arccos(a / b)
            inner = 2 * (a * (PI - p0) + b * np.sin(p0))
        return inner * np.sin(tp)

    kink = [abs(PI / 2 - omega)] if abs(PI / 2 - omega) < sigma else None
    val, _ = integrate.quad(ring, 0.0, sigma, points=kink, epsabs=1e-14, epsrel=1e-12, limit=200)
    return val / PI


def cap_monte_carlo(omega, sigma, n_side=1000, seed=0):
    """I_sub by jittered-stratified Monte Carlo over the cap (uniform in solid angle)."""
    rng = np.random.default_rng(seed)
    i, j = np.meshgrid(np.arange(n_side), np.arange(n_side), indexing="ij")
    u = (i + rng.random(i.shape)) / n_side
    ph = 2 * PI * (j + rng.random(j.shape)) / n_side
    ct = 1 - u * (1 - np.cos(sigma))
    st = np.sqrt(1 - ct**2)
    x, z = st * np.cos(ph), ct
    zr = -x * np.sin(omega) + z * np.cos(omega)  # cap centre rotated to angle ω from n = +z
    return 2 * PI * (1 - np.cos(sigma)) * np.mean(np.maximum(zr, 0)) / PI


# --------------------------------------------------------------------------- sphere: closed form


def test_sphere_band_form_equals_design_formula(x64):
    omega = np.linspace(0, PI, 181)
    for sigma in [0.05, 0.2, 0.6, 1.0, 1.4, 1.55]:
        ref = np.array([snyder_design(w, sigma) for w in omega])
        got = np.asarray(cap(np.cos(omega), np.sin(sigma))) * np.sin(sigma) ** 2
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-13)  # reached 2e-14


# band points, seams and the wholly-visible side
SPHERE_CASES = [
    (0.1, 0.2),
    (PI / 2 - 0.15, 0.3),
    (PI / 2, 0.3),
    (PI / 2 + 0.2, 0.3),
    (PI / 2 + 0.28, 0.3),
    (1.2, 0.7),
    (2.0, 1.2),
    (0.4, 1.3),
    (PI / 2 - 0.005, 0.01),
    (PI / 2 + 0.004, 0.01),
]


@pytest.mark.parametrize("omega,sigma", SPHERE_CASES)
def test_sphere_vs_quadrature_and_monte_carlo(x64, omega, sigma):
    got = float(cap(np.cos(omega), np.sin(sigma))) * np.sin(sigma) ** 2
    quad = cap_quadrature(omega, sigma)
    assert abs(got - quad) <= 1e-9 * max(quad, 1e-300) + 1e-15
    mc = cap_monte_carlo(omega, sigma)
    assert abs(got - mc) <= 1e-3 * got, (got, mc)


def test_sphere_limits(x64):
    c = np.cos(np.linspace(0, PI, 401))
    # σ = π/2: the light fills the hemisphere, the constant-weighted sky
    np.testing.assert_allclose(cap(c, 1.0), hemisphere_constant(c), atol=1e-14)
    # σ → 0: the clamped cosine
    np.testing.assert_allclose(cap(c, 0.0), np.maximum(c, 0), atol=0)


def test_small_cap_limit_is_second_order(x64):
    """The small-disc derivation: its error against the exact form is O(σ³) absolute (O(σ²)
    relative to the band's scale sin σ), and it joins the outer branches exactly."""
    c_of = lambda s: np.concatenate([np.cos(np.linspace(0, PI, 2001)), [s, -s]])
    ratios = []
    for sigma in [0.3, 0.03, 0.003]:
        s = np.sin(sigma)
        err = np.max(np.abs(small_cap(c_of(s), s) - cap(c_of(s), s)))
        ratios.append(err / (s * sigma**2))
    assert max(ratios) < 0.07  # measured 0.0645 ... 0.0640
    assert abs(ratios[1] / ratios[2] - 1) < 0.02  # the σ² law holds: constant ratio
    t = np.linspace(-1, 1, 5)
    for s in [0.01, 0.3]:
        np.testing.assert_allclose(small_cap(np.array([s, -s]), s), [s, 0.0], atol=1e-15)
        assert np.all(np.diff(np.asarray(small_cap(s * t, s))) >= 0)


def test_sphere_float32_has_no_cancellation():
    """The band form is evaluated without catastrophic cancellation: float32 agrees with float64
    (at the same rounded inputs) to a few ulps of the band's scale sin σ, down to σ = 1e-6."""
    w = np.linspace(0, PI, 2001)
    for sigma in [1e-6, 1e-4, 1e-2, 0.3, 1.5]:
        c32, s32 = np.cos(w).astype(np.float32), np.float32(np.sin(sigma))
        got = np.asarray(cap(jnp.asarray(c32), jnp.asarray(s32)))
        assert got.dtype == np.float32
        with jax.enable_x64(True):
            r64 = np.asarray(cap(jnp.asarray(c32, jnp.float64), jnp.float64(s32)))
        assert np.max(np.abs(got - r64)) <= 1e-6 * s32, sigma  # reached 1.6e-7


def test_sphere_light_tends_to_point_light(x64):
    rng = np.random.default_rng(1)
    X = rng.normal(size=(200, 3)) + np.array([0, 0, 3.0])
    n = rng.normal(size=(200, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    P = np.array([0.2, -0.5, 0.0])
    r = np.linalg.norm(P - X, axis=-1)
    fo = PowerFalloff([0.1, 0.2, 1.0], 2.0)
    pt = irr(PointLight(P, 3.0, falloff=fo), X, n)
    for R in [1e-6 * float(r.min()), 0.0]:
        sph = irr(SphereLight(P, R, 3.0, falloff=fo), X, n)
        assert np.max(np.abs(sph - pt)) <= 1e-6 * np.max(pt)
    with jax.enable_x64(False):  # float32, the default
        sph32 = irr(SphereLight(P, 1e-6, 3.0), X, n)
        pt32 = irr(PointLight(P, 3.0), X, n)
        assert sph32.dtype == jnp.float32 and np.max(np.abs(sph32 - pt32)) <= 1e-6 * float(np.max(pt32))


def test_sphere_light_physical_normalisation(x64):
    """With att = r², E = π L I_sub for a sphere of radiance L = I0/(π R²)."""
    P, R, I0 = np.array([0.0, 0, 0]), 0.4, 2.0
    X = np.array([[0.0, 0, 1.0], [0.3, 0, 0.9]])
    n = np.array([tilt(1.3), tilt(2.0)]) * [1, 1, -1]
    l = (P - X) / np.linalg.norm(P - X, axis=-1, keepdims=True)
    om = np.arccos(np.sum(n * l, -1))
    sg = np.arcsin(R / np.linalg.norm(P - X, axis=-1))
    ref = [PI * I0 / (PI * R**2) * snyder_design(o, s) for o, s in zip(om, sg)]
    np.testing.assert_allclose(SphereLight(P, R, I0).irradiance(X, n), ref, rtol=1e-12)


def test_sphere_light_inside_and_touching_is_finite(x64):
    P, R = jnp.zeros(3), 1.0
    X = jnp.array([[0.0, 0, 0.5], [0.0, 0, 1.0], [0, 0, 0.0], [0, 0, 1.0 + 1e-12]])
    n = jnp.array([[0.0, 0, -1], [0.6, 0, -0.8], [0, 0, -1], [0, 0, -1]])
    light = SphereLight(P, R, 1.0)
    E = light.irradiance(X, n)
    assert all_finite(E)
    # clamped at contact: (1 + cos ω)/2 / att(R)
    np.testing.assert_allclose(E[:2], (1 + np.array([1.0, 0.8])) / 2, rtol=1e-12)
    f = lambda p, rad, x: jnp.sum(SphereLight(p, rad, 1.0).irradiance(x, n))
    assert all_finite(jax.jit(jax.grad(f, argnums=(0, 1, 2)))(P, R, X))
    assert all_finite(jax.jit(jax.hessian(f, argnums=(0, 1)))(P, R, X))


# --------------------------------------------------------------------------- sphere: gradients


def _cap_seam_points():
    pts = []
    for sigma in [0.3, 1.0]:
        for base in [PI / 2 - sigma, PI / 2 + sigma, PI / 2]:
            for off in [-1e-2, -1e-3, 1e-3, 1e-2]:
                pts.append((base + off, sigma))
    pts += [(0.05, 1.4), (PI - 0.05, 1.4), (1.0, 1e-2), (PI / 2 + 0.005, 1e-2), (PI / 2 - 0.009, 1e-2)]
    return np.array(pts)


def test_sphere_cap_check_grads_near_seams(x64):
    """ω = π/2 ± σ ± 1e-3, ± 1e-2, around π/2, near ω = 0 and π with a big cap, a small cap."""
    omega, sigma = _cap_seam_points().T
    grads2(sphere_cap_irradiance, jnp.asarray(np.cos(omega)), jnp.asarray(np.sin(sigma)))


def test_sphere_cap_grads_finite_on_seams():
    """Exactly on the seams |cos ω| = sin σ, at ω = 0, π/2, π, at σ → 0 and σ = π/2."""
    f = sphere_cap_irradiance
    both = lambda c, s: (f(c, s), jax.grad(f, argnums=(0, 1))(c, s), jax.hessian(f, argnums=(0, 1))(c, s))
    for dtype in ("float32", "float64"):
        with jax.enable_x64(dtype == "float64"):
            dt = jnp.dtype(dtype)
            ss = jnp.asarray([0.0, 1e-6, 1e-3, 0.3, 0.9, 1.0], dt)
            cs = jnp.concatenate([ss, -ss, jnp.asarray([0.0, 1.0, -1.0], dt)])
            c, s = [a.ravel() for a in jnp.meshgrid(cs, ss, indexing="ij")]
            out = jax.jit(jax.vmap(both))(c, s)
            assert all_finite(out), dtype


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_sphere_dense_sweep_finite(dtype):
    with jax.enable_x64(dtype == "float64"):
        dt = jnp.dtype(dtype)
        w = jnp.linspace(0, PI, 2001, dtype=dt)
        sig = jnp.asarray(np.concatenate([np.logspace(-6, np.log10(1.5), 40), [PI / 2]]), dt)
        c, s = jnp.cos(w)[:, None], jnp.sin(sig)[None, :]
        c, s = jnp.broadcast_to(c, (w.size, sig.size)), jnp.broadcast_to(s, (w.size, sig.size))
        f = sphere_cap_irradiance
        val = jax.jit(f)(c, s)
        gc, gs = jax.jit(jax.vmap(jax.vmap(jax.grad(f, argnums=(0, 1)))))(c, s)
        assert val.dtype == dt and all_finite(val, gc, gs)
        assert float(jnp.min(val)) >= 0 and float(jnp.max(val)) <= 1 + 1e-6
        # through the light: gradients w.r.t. position and radius
        X = jnp.stack([jnp.sin(w), jnp.zeros_like(w), jnp.cos(w)], -1) * -1.0  # light at origin, distance 1
        n = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 1.0], dt), X.shape)

        def E(p, rad):
            return jnp.sum(SphereLight(p, rad, 1.0).irradiance(X, n))

        val_grad = jax.jit(jax.value_and_grad(E, argnums=(0, 1)))
        for rad in [1e-6, 0.02, 0.5, 0.999, 1.0, 1.5]:
            assert all_finite(val_grad(jnp.zeros(3, dt), jnp.asarray(rad, dt))), rad


def _normals_at(omegas, light_dir):
    """Unit normals at angles ω from the unit ``light_dir`` (rotations about an axis ⟂ to it)."""
    ld = np.asarray(light_dir, float) / np.linalg.norm(light_dir)
    perp = np.cross(ld, [0.0, 1.0, 0.0])
    perp /= np.linalg.norm(perp)
    return jnp.asarray([np.cos(w) * ld + np.sin(w) * perp for w in omegas])


SPHERE_GRAD_CASES = [  # (R/r, angles ω): band points, seams ± 2e-3, contact R/r = 0.999
    (math.sin(0.3), [PI / 2 - 0.3 + 2e-3, PI / 2 + 0.3 - 2e-3, PI / 2 + 0.3 + 2e-3, PI / 2 - 0.3 - 2e-3, 0.7, PI / 2]),
    (0.5, [PI / 2 + 1e-2, 0.2]),
    (0.999, [1.0, 2.5]),
    (0.1, [0.7, PI / 2 - 1e-2]),
]


@pytest.mark.parametrize("rel_radius,omegas", SPHERE_GRAD_CASES)
def test_sphere_light_check_grads(x64, rel_radius, omegas):
    """All parameters (position, radius, intensity, attenuation, falloff axis and exponent),
    points and normals."""
    ld = np.array([0.1, -0.2, -1.0])
    P = jnp.asarray(2.0 * ld / np.linalg.norm(ld))
    n = _normals_at(omegas, ld)
    X = jnp.zeros_like(n)
    att = jnp.asarray([0.1, 0.2, 1.0])

    def f(p, rad, x, nn, i0, a, ax, e):
        return SphereLight(p, rad, i0, a, falloff=PowerFalloff(ax, e)).irradiance(x, nn)

    grads2(
        f,
        P,
        jnp.float64(2.0 * rel_radius),
        X,
        n,
        jnp.float64(1.5),
        att,
        -P + jnp.asarray([0.1, 0.0, 0.0]),
        jnp.float64(1.5),
    )


def test_sphere_light_check_grads_tiny_radius(x64):
    """σ → 0 (R = 1e-6 r); the radius enters as R = 1e-6 r · k so the FD step stays relative."""
    ld = np.array([0.0, 0.0, -1.0])
    n = _normals_at([0.5, PI / 2 - 1e-2, PI / 2 + 1e-2], ld)
    X = jnp.zeros_like(n)
    f = lambda p, k, x, nn: SphereLight(p, 2e-6 * k, 1.0).irradiance(x, nn)
    grads2(f, jnp.asarray(2.0 * ld), jnp.float64(1.0), X, n)
    # in the band of a tiny cap (|cos ω| < sin σ = 1e-6): scaled coordinates again
    f = lambda t, k: sphere_cap_irradiance(1e-6 * t, 1e-6 * k)
    grads2(f, jnp.asarray([-0.9, -0.3, 0.0, 0.5, 0.95]), jnp.float64(1.0))


def test_zero_length_vectors_are_finite(x64):
    """Zero normals, a point at the light's centre, zero axes (after construction): finite."""
    X = jnp.array([[0.0, 0, 2.0], [0.0, 0, 0.0]])
    n = jnp.array([[0.0, 0, 0.0], [0.0, 0, -1.0]])
    verts = jnp.array([[-1.0, -1, 0], [1.0, -1, 0], [1.0, 1, 0], [-1.0, 1, 0]])
    lights = [
        PointLight(jnp.zeros(3), 1.0),
        SphereLight(jnp.zeros(3), 0.0, 1.0),
        SphereLight(jnp.zeros(3), 0.3, 1.0),
        DiscLight(jnp.zeros(3), [0, 0, 1.0], 0.5),
        PolygonLight(verts[::-1]),
        HemisphereLight(),
        SHLight(jnp.arange(9.0)),
    ]
    for light in lights:
        f = lambda lt, x, nn: (
            jnp.sum(lt.irradiance(x, nn)) + jnp.sum(lt.specular_source(x)[1]) + jnp.sum(lt.specular_source(x)[0])
        )
        g = eqx_grad(f, light, X, n)
        assert all_finite(light.irradiance(X, n), light.specular_source(X), g), type(light).__name__


def eqx_grad(f, light, *args):
    return eqx.filter_jit(eqx.filter_grad(lambda lt, a: f(lt, *a)))(light, args), jax.jit(
        jax.grad(lambda a: f(light, *a))
    )(args)


# --------------------------------------------------------------------------- validation (falloffs: test_falloff.py)


@pytest.mark.parametrize(
    "make,word",
    [
        (lambda: PowerFalloff([0, 0, 1], -1.0), "exponent"),
        (lambda: PowerFalloff([0, 0, 1], 1.0, softness=0.0), "softness"),
        (lambda: PowerFalloff([0, 0, 0], 1.0), "axis"),
        (lambda: BeamFalloff([0, 0, 1], 0.8, 0.5), "beam"),
        (lambda: BeamFalloff([0, 0, 1], -0.1, 0.5), "beam"),
        (lambda: BeamFalloff([0, 0, 1], 0.1, 0.5, corner=0.5), "corner"),
        (lambda: BeamFalloff([0, 0, 1], 0.1, 0.5, profile="spot"), "profile"),
        (lambda: SphereLight([0, 0, 0], -0.1), "radius"),
        (lambda: PointLight([0, 0, 0], attenuation=(0, 0, -1)), "attenuation"),
        (lambda: DiscLight([0, 0, 0], [0, 0, 1], -1.0), "radius"),
        (lambda: DiscLight([0, 0, 0], [0, 0, 1], 1.0, rings=0), "rings"),
        (lambda: PolygonLight(np.zeros((2, 3))), "vertices"),
        (lambda: PolygonLight(np.zeros((3, 3))), "vertices"),
        (lambda: HemisphereLight(weighting="sky"), "weighting"),
        (lambda: HemisphereLight(mix=1.5), "mix"),
        (lambda: HemisphereLight(mix=0.5, weighting="cosine"), "mix"),
        (lambda: SHLight(np.zeros(4)), "coeffs"),
    ],
)
def test_bad_parameters_raise(make, word):
    with pytest.raises(ValueError, match=word):
        make()


# --------------------------------------------------------------------------- disc light


def test_disc_on_axis_exact_and_converges(x64):
    R, d = 0.5, 2.0
    X, n = jnp.asarray([[0.0, 0, d]]), jnp.asarray([[0.0, 0, -1.0]])
    for rings in (4, 8, 32):
        E = irr(DiscLight([0, 0, 0], [0, 0, 1], R, 1.0, rings=rings), X, n)
        assert abs(float(E[0]) - 1 / (R**2 + d**2)) <= 1e-10 * (1 / d**2)  # reached 6e-14
    # off axis, with the receiver's horizon cutting the disc: rings 8 vs 32 (and segments 64)
    rng = np.random.default_rng(2)
    X = jnp.asarray(rng.normal(size=(50, 3)) * 0.6 + [0, 0, 0.8])
    n = jnp.asarray(rng.normal(size=(50, 3)))
    n = n / jnp.linalg.norm(n, axis=-1, keepdims=True)
    e8 = irr(DiscLight([0, 0, 0], [0.2, 0, 1], R, rings=8, segments=16), X, n)
    e32 = irr(DiscLight([0, 0, 0], [0.2, 0, 1], R, rings=32, segments=64), X, n)
    fine = DiscLight([0, 0, 0], [0.2, 0, 1], R, rings=64, segments=128)
    e64 = irr(fine, X, n)
    scale = float(jnp.max(e64))
    # where neither the receiver's horizon nor the disc's plane cuts the disc the integrand is
    # smooth and Gauss–Legendre × uniform-θ converges fast; a cut leaves a kink, O(h²)
    q, _ = fine.sample_points()
    side = jnp.sign(jnp.einsum("pjk,pk->pj", q[None] - X[:, None], n))
    height = jnp.abs((X - fine.position) @ fine.axis)
    smooth = (jnp.abs(jnp.sum(side, -1)) == side.shape[-1]) & (height > R)  # uncut, not near-singular
    assert int(jnp.sum(smooth)) >= 10
    assert float(jnp.max(jnp.abs(e8 - e32)[smooth])) <= 1e-7 * scale  # reached 2.2e-8
    assert float(jnp.max(jnp.abs(e32 - e64))) <= 1e-3 * scale  # reached 3e-4
    assert float(jnp.max(jnp.abs(e8 - e64))) <= 3e-2 * scale  # reached 2.0e-2


def test_disc_far_field_is_point_light_with_emitter_cosine(x64):
    S = np.array([0.3, -0.2, 1.0])
    S /= np.linalg.norm(S)
    rng = np.random.default_rng(3)
    X = jnp.asarray(rng.normal(size=(30, 3)) + [0, 0, 5.0])
    n = -X / jnp.linalg.norm(X, axis=-1, keepdims=True)
    R = 1e-3
    disc = irr(DiscLight([0, 0, 0], S, R, 2.0), X, n)
    point = irr(PointLight([0, 0, 0], 2.0, falloff=PowerFalloff(S, 1.0)), X, n)
    np.testing.assert_allclose(disc, point, rtol=1e-6)
    # facing away: zero
    away = irr(DiscLight([0, 0, 0], -S, 0.5, 2.0), X, n)
    assert float(jnp.max(jnp.abs(away))) == 0.0


def test_disc_check_grads(x64):
    X = jnp.asarray([[0.2, 0.1, 1.5], [0.9, -0.3, 0.4]])
    n = jnp.asarray([[0.0, 0.0, -1.0], [-0.8, 0.0, -0.6]])
    f = lambda p, ax, rad, i0, x, nn: DiscLight(p, ax, rad, i0, rings=4, segments=8).irradiance(x, nn)
    for ax in ([0.1, 0.2, 1.0], [0.0, 0.0, 1.0], [0.5, 0.0, 0.5], [0.3, 0.1, -1.0]):
        grads2(f, jnp.zeros(3), jnp.asarray(ax), jnp.float64(0.3), jnp.float64(2.0), X, n)
    # exactly ±z: Rodrigues' frame is the identity / the half turn, gradients finite
    for ax in ([0.0, 0.0, 1.0], [0.0, 0.0, -1.0]):
        g = jax.grad(lambda a: jnp.sum(f(jnp.zeros(3), a, 0.3, 1.0, X, n)))(jnp.asarray(ax))
        assert all_finite(g)
    v = jnp.asarray([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])
    for ax in ([0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.6, 0.0, 0.8]):
        Rv = L.rotate_z_to(jnp.asarray(ax), v)
        np.testing.assert_allclose(Rv @ Rv.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(Rv[2], ax, atol=1e-12)
        assert abs(float(jnp.linalg.det(Rv)) - 1) < 1e-12


# --------------------------------------------------------------------------- polygon light


def polygon_monte_carlo(verts, X, n, n_side=700, seed=0):
    """∫ max(n·l, 0) max(-N·l, 0)/r² dA / π over a convex polygon (jittered, triangle fan)."""
    rng = np.random.default_rng(seed)
    N = np.cross(verts[1] - verts[0], verts[2] - verts[0])
    N /= np.linalg.norm(N)
    total = 0.0
    for k in range(1, len(verts) - 1):
        a, b, c = verts[0], verts[k], verts[k + 1]
        area = 0.5 * np.linalg.norm(np.cross(b - a, c - a))
        i, j = np.meshgrid(np.arange(n_side), np.arange(n_side), indexing="ij")
        u, v = (i + rng.random(i.shape)) / n_side, (j + rng.random(j.shape)) / n_side
        flip = u + v > 1
        u, v = np.where(flip, 1 - u, u), np.where(flip, 1 - v, v)
        Q = a + u[..., None] * (b - a) + v[..., None] * (c - a)
        d = Q - X
        r2 = np.sum(d * d, -1)
        l = d / np.sqrt(r2)[..., None]
        f = np.maximum(l @ n, 0) * np.maximum(-(l @ N), 0) / r2
        total += area * f.mean()
    return total / PI


# lit side faces the point (-z); vertices counter-clockwise seen from X
POLYS = {
    "square_above": np.array([[-0.5, -0.5, -1.0], [-0.5, 0.5, -1.0], [0.5, 0.5, -1.0], [0.5, -0.5, -1.0]]),
    "triangle_tilted": np.array([[0.2, -0.4, -0.8], [-0.6, 0.1, -1.2], [0.5, 0.6, -1.0]]),
}


@pytest.mark.parametrize("poly", list(POLYS))
@pytest.mark.parametrize("omega", [0.0, 0.6, 1.3, 1.7])
def test_polygon_vs_monte_carlo(x64, poly, omega):
    verts = POLYS[poly]
    if np.dot(np.cross(verts[1] - verts[0], verts[2] - verts[0]), verts[0]) > 0:
        verts = verts[::-1]
    X = np.zeros(3)
    n = np.array([np.sin(omega), 0.0, -np.cos(omega)])  # tilted towards +x; ω = 1.3, 1.7 cross the horizon
    got = float(L.lambert_polygon(jnp.asarray(verts), jnp.asarray(X)[None], jnp.asarray(n)[None])[0])
    mc = polygon_monte_carlo(verts, X, n)
    assert abs(got - mc) <= 1e-3 * max(got, 1e-3), (got, mc)
    E = PolygonLight(verts, 2.0).irradiance(jnp.asarray(X)[None], jnp.asarray(n)[None])
    np.testing.assert_allclose(E[0], 2.0 * PI * max(got, 0.0), rtol=1e-12)
    # from behind: the same polygon, reversed orientation, emits nothing towards X
    assert float(PolygonLight(verts[::-1], 2.0).irradiance(jnp.asarray(X)[None], jnp.asarray(n)[None])[0]) == 0.0


def test_polygon_vertex_on_horizon_is_continuous_and_finite(x64):
    verts = jnp.asarray(POLYS["square_above"][::-1].copy())
    X = jnp.zeros((1, 3))
    # tilt the normal so that the horizon plane passes exactly through vertex 0 (and 3)
    v0 = verts[0]
    for target in [verts[0], verts[1]]:
        perp = jnp.cross(
            target, jnp.asarray([0.0, 1.0, 0.0]) if abs(float(target[1])) < 0.9 else jnp.asarray([1.0, 0, 0])
        )
        n0 = perp / jnp.linalg.norm(perp)
        n0 = jnp.where(jnp.dot(n0, jnp.asarray([0.0, 0, -1])) < 0, -n0, n0)
        assert abs(float(jnp.dot(n0, target))) < 1e-15
        f = lambda nn: L.lambert_polygon(verts, X, nn[None])[0]
        at = f(n0)
        for h in [1e-9, -1e-9]:
            moved = n0 + h * target / jnp.linalg.norm(target)
            assert abs(float(f(moved / jnp.linalg.norm(moved))) - float(at)) < 1e-8
        g = jax.grad(f)(n0)
        hs = jax.hessian(f)(n0)
        gv = jax.grad(lambda v: L.lambert_polygon(v, X, n0[None])[0])(verts)
        assert all_finite(at, g, hs, gv)
    del v0


def test_polygon_check_grads(x64):
    verts = jnp.asarray(POLYS["triangle_tilted"][::-1].copy())
    X = jnp.asarray([[0.05, 0.0, 0.02]])
    for omega in [0.4, 1.3, 1.8]:
        n = jnp.asarray([[np.sin(omega), 0.1, -np.cos(omega)]])
        n = n / jnp.linalg.norm(n)
        grads2(lambda v, x, nn, rad: PolygonLight(v, rad).irradiance(x, nn), verts, X, n, jnp.float64(1.5))


def test_polygon_far_field_and_specular_source(x64):
    h = 1e-3
    sq = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])  # right-hand normal +z
    X = jnp.asarray([[0.3, 0.2, 3.0], [-0.5, 0.1, 2.0]])
    n = jnp.asarray([[0.0, 0.0, -1.0], [0.3, 0.0, -1.0]])
    n = n / jnp.linalg.norm(n, axis=-1, keepdims=True)
    poly = PolygonLight(sq, 5.0)
    point = irr(PointLight([0, 0, 0.0], 5.0 * (2 * h) ** 2, falloff=PowerFalloff([0, 0, 1.0], 1.0)), X, n)
    np.testing.assert_allclose(poly.irradiance(X, n), point, rtol=1e-6)
    l, e = poly.specular_source(X)
    lp, ep = PointLight([0, 0, 0.0], 5.0 * (2 * h) ** 2, falloff=PowerFalloff([0, 0, 1.0], 1.0)).specular_source(X)
    np.testing.assert_allclose(l, lp, atol=1e-12)
    np.testing.assert_allclose(e, ep, rtol=1e-10)


def test_area_point_limit_is_the_far_field_of_stacked_discs_and_polygons(x64):
    """area_point_limit: a rig of discs or polygons as the point lights they become far away."""
    from sfs_jax.model.lights import area_point_limit, stack

    rng = np.random.default_rng(5)
    X = jnp.asarray(rng.normal(size=(20, 3)) * 0.2 + [0, 0, 4.0])
    n = -X / jnp.linalg.norm(X, axis=-1, keepdims=True)
    axes = [np.array([0.2, 0.1, 1.0]), np.array([-0.3, 0.2, 1.0])]
    discs = stack([DiscLight(c, a, 1e-3, i) for c, a, i in zip(([0, 0, 0.0], [0.5, 0, 0.0]), axes, (2.0, 3.0))])
    h = 1e-3
    sq = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
    polys = stack([PolygonLight(sq + [0.2, 0.0, 0.0], 5.0), PolygonLight(sq - [0.0, 0.3, 0.0], 4.0)])
    for rig in (discs, polys):
        pts = area_point_limit(rig)
        assert isinstance(pts, PointLight) and pts.position.shape == (2, 3)
        area = jax.vmap(lambda li: li.irradiance(X, n))(rig)
        point = jax.vmap(lambda li: li.irradiance(X, n))(pts)
        np.testing.assert_allclose(point, area, rtol=1e-5)
    with pytest.raises(TypeError, match="disc or polygon"):
        area_point_limit(PointLight([0, 0, 0.0]))


# --------------------------------------------------------------------------- hemisphere light


def sky_monte_carlo(omega, m, n_side=600, seed=0):
    """E/(π L_z) for sky radiance L_z((1 - m) + m cos θ) by stratified sampling of the upper
    hemisphere (uniform in solid angle)."""
    rng = np.random.default_rng(seed)
    i, j = np.meshgrid(np.arange(n_side), np.arange(n_side), indexing="ij")
    ct = (i + rng.random(i.shape)) / n_side
    ph = 2 * PI * (j + rng.random(j.shape)) / n_side
    st = np.sqrt(1 - ct**2)
    s = np.stack([st * np.cos(ph), st * np.sin(ph), ct], -1)
    nv = tilt(omega)
    f = ((1 - m) + m * ct) * np.maximum(s @ nv, 0)
    return 2 * PI * f.mean() / PI


@pytest.mark.parametrize("omega", [0.0, 0.5, 1.2, PI / 2, 2.2, 3.0])
def test_hemisphere_vs_monte_carlo(x64, omega):
    c = np.cos(omega)
    assert abs(float(hemisphere_constant(c)) - sky_monte_carlo(omega, 0.0)) <= 1e-3 * max(
        float(hemisphere_constant(c)), 1e-2
    )
    assert abs(float(hemisphere_cosine(c)) - sky_monte_carlo(omega, 1.0)) <= 1e-3 * max(
        float(hemisphere_cosine(c)), 1e-2
    )
    up = np.array([0.0, -1.0, 0.0])
    nv = np.array([np.sin(omega), -np.cos(omega), 0.0])  # at angle ω from up
    E = HemisphereLight(up, 3.0).irradiance(jnp.zeros((1, 3)), jnp.asarray(nv)[None])
    ref = 3.0 * sky_monte_carlo(omega, 2 / 3)
    assert abs(float(E[0]) - ref) <= 1e-3 * max(ref, 1e-2)


def test_hemisphere_grads(x64):
    for c in [np.cos(0.05), 0.3, -0.4, np.cos(PI - 0.05)]:
        grads2(hemisphere_cosine, jnp.float64(c))
        grads2(
            lambda nn, up, i, m: HemisphereLight(up, i, m).irradiance(jnp.zeros((1, 3)), nn),
            jnp.asarray([[np.sqrt(1 - c * c), c, 0.0]]),
            jnp.asarray([0.0, 1.0, 0.0]),
            jnp.float64(2.0),
            jnp.float64(0.4),
        )
    # exactly facing the zenith / nadir: the closed-form slope (2/3π)(π - ω)
    for c, slope in [(1.0, 2 / 3), (-1.0, 0.0)]:
        g = jax.grad(hemisphere_cosine)(jnp.float64(c))
        assert abs(float(g) - slope) < 1e-12
        assert all_finite(jax.hessian(hemisphere_cosine)(jnp.float64(c)))


# --------------------------------------------------------------------------- spherical harmonics


def test_sh_projection_matches_quadrature(x64):
    """sh_project_cap against a direct quadrature of the cap radiance against sh_basis."""
    d, sigma = np.array([0.3, -0.5, 0.8]), 0.7
    d /= np.linalg.norm(d)
    ct, wt = np.polynomial.legendre.leggauss(400)
    ph = (np.arange(800) + 0.5) * 2 * PI / 800
    CT, PH = np.meshgrid(ct, ph, indexing="ij")
    st = np.sqrt(1 - CT**2)
    s = np.stack([st * np.cos(PH), st * np.sin(PH), CT], -1)
    w = np.outer(wt, np.full(800, 2 * PI / 800))
    # smooth the cap edge out of the comparison: a cap is discontinuous, so use σ at a node-free
    # tolerance (GL in cos θ about z does not follow the tilted edge); 1e-3 is plenty
    inside = (s @ d) >= np.cos(sigma)
    coeffs = np.einsum("ij,ijk->k", w * inside, np.asarray(L.sh_basis(jnp.asarray(s))))
    np.testing.assert_allclose(sh_project_cap(d, sigma, 2.0), 2.0 * coeffs, atol=3e-3)


def test_sh_hemisphere_cap_is_exact(x64):
    """σ = π/2: the cap's irradiance is linear in cos ω, so order 2 reproduces it exactly."""
    up = np.array([0.0, -1.0, 0.0])
    w = np.linspace(0, PI, 181)
    nv = np.stack([np.sin(w), -np.cos(w), 0 * w], -1)
    E = SHLight(sh_project_cap(up, PI / 2, 1.0)).irradiance(jnp.zeros_like(jnp.asarray(nv)), jnp.asarray(nv))
    np.testing.assert_allclose(E, PI * hemisphere_constant(np.cos(w)), atol=1e-12)
    E2 = HemisphereLight(up, PI, weighting="constant").irradiance(jnp.zeros_like(jnp.asarray(nv)), jnp.asarray(nv))
    np.testing.assert_allclose(E, E2, atol=1e-12)


def test_sh_cap_error_bound(x64):
    """Order-2 SH irradiance of a cap vs the exact sphere-cap irradiance.

    The error is the l ≥ 3 tail.  It does not vanish for small caps: as σ → 0 the cap is a
    delta and the SH irradiance tends to the order-2 clamped cosine, π L sin²σ (1/4 + c/2 +
    (5/16) P2(c)), whose largest error is 3/32 of the peak (at the horizon, c = 0) and 1/16 at
    c = ±1.  Measured over σ ∈ [1e-4, π/2]: the error is largest in that limit, so 3/32 of the
    peak bounds it for every cap; it is 0 at σ = π/2."""
    w = np.linspace(0, PI, 2001)
    nv = jnp.asarray(np.stack([np.sin(w), 0 * w, np.cos(w)], -1))
    errs = []
    for sigma in [1e-4, 1e-2, 0.1, 0.3, 0.6, 1.0, 1.3, 1.5, PI / 2]:
        esh = np.asarray(sh_irradiance(sh_project_cap([0, 0, 1.0], sigma, 1.0), nv))
        ex = PI * np.sin(sigma) ** 2 * np.asarray(cap(np.cos(w), np.sin(sigma)))
        errs.append(np.max(np.abs(esh - ex)) / ex[0])
        if sigma == 1e-4:
            c = np.cos(w)
            clamped_cos2 = 0.25 + c / 2 + 5 / 16 * (3 * c * c - 1) / 2
            np.testing.assert_allclose(esh / ex[0], clamped_cos2, atol=1e-7)
    errs = np.array(errs)
    assert np.all(errs <= 3 / 32 + 1e-9)
    # the bound is reached in the small-cap limit, up to the exact horizon value (2/3π) σ
    assert abs(errs[0] - 3 / 32) < 2 / (3 * PI) * 1e-4 * 1.01
    assert np.all(np.diff(errs[:6]) < 0)  # and shrinks as the cap grows (to σ = 1)
    assert errs[-1] < 1e-12


def test_sh_light_colour_and_grads(x64):
    co = jnp.stack([sh_project_cap([0, 0, -1.0], 0.4, 1.0), sh_project_cap([0.5, 0, -1.0], 0.3, 0.5)], -1)  # (9, 2)
    X = jnp.zeros((3, 3))
    n = jnp.asarray([[0.0, 0, -1], [0.6, 0, -0.8], [0, 1.0, 0]])
    E = SHLight(co).irradiance(X, n)
    assert E.shape == (3, 2)
    np.testing.assert_allclose(E[:, 0], SHLight(co[:, 0]).irradiance(X, n), rtol=1e-12)
    grads2(lambda c, nn: SHLight(c).irradiance(X, nn), co, n)
    grads2(lambda d, s: sh_project_cap(d, s, 2.0), jnp.asarray([0.2, 0.1, -1.0]), jnp.float64(0.5))


# --------------------------------------------------------------------------- stacking


def _rigs(dt):
    verts = np.array([[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [0.5, 0.5, 0.0], [-0.5, 0.5, 0.0]])
    return {
        "point": [PointLight([k, 0.0, 0.0], 1.0 + k, falloff=PowerFalloff([0, 0, 1.0], 1.0 + k)) for k in range(3)],
        "beam": [PointLight([k, 0.0, 0.0], 1.0, falloff=BeamFalloff([0.1 * k, 0, 1.0], 0.2, 0.9)) for k in range(3)],
        "sphere": [SphereLight([k, 0.0, 0.0], 0.1 + 0.2 * k, 1.0) for k in range(3)],
        "disc": [DiscLight([k, 0.0, 0.0], [0.1 * k, 0, 1.0], 0.3, 1.0, rings=3, segments=6) for k in range(3)],
        "polygon": [PolygonLight(verts + [k, 0, 0], 1.0 + k) for k in range(3)],
        "hemisphere": [HemisphereLight([0, -1.0, 0.1 * k], 1.0, 0.3 * k) for k in range(3)],
        "sh": [SHLight(sh_project_cap([0.1 * k, 0, 1.0], 0.5, 1.0)) for k in range(3)],
    }


@pytest.mark.parametrize("name", ["point", "beam", "sphere", "disc", "polygon", "hemisphere", "sh"])
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_stack_and_vmap(name, dtype):
    with jax.enable_x64(dtype == "float64"):
        dt = jnp.dtype(dtype)
        rng = np.random.default_rng(4)
        X = jnp.asarray(rng.normal(size=(4, 5, 3)) * 0.3 + [0, 0, 2.0], dt)
        n = jnp.asarray(rng.normal(size=(4, 5, 3)) + [0, 0, -2.0], dt)
        n = n / jnp.linalg.norm(n, axis=-1, keepdims=True)
        lights = _rigs(dt)[name]
        rig = stack(lights)
        assert L.num_lights(rig) == 3
        E = jax.jit(jax.vmap(lambda lt: lt.irradiance(X, n)))(rig)
        l, e = jax.vmap(lambda lt: lt.specular_source(X))(rig)
        assert E.shape == (3, 4, 5) and l.shape == (3, 4, 5, 3) and e.shape == (3, 4, 5)
        assert E.dtype == dt and e.dtype == dt
        for k, light in enumerate(lights):
            np.testing.assert_allclose(
                E[k], light.irradiance(X, n), rtol=1e-5 if dt == jnp.float32 else 1e-12, atol=1e-7
            )
        assert all_finite(E, l, e)
