"""Point light and emission profiles (PowerFalloff, BeamFalloff): values against their formulas,
check_grads (orders 1 and 2, fwd and rev, float64) inside PointLight and SphereLight away from
each profile's kinks, finite gradients on them."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_lights import _normals_at, all_finite, grads2

from sfs_jax import lights as L
from sfs_jax.model.lights import BeamFalloff, PointLight, PowerFalloff, SphereLight

PI = math.pi


def test_point_light_check_grads_near_horizon(x64):
    ld = np.array([0.2, 0.0, -1.0])
    P = jnp.asarray(2.0 * ld)
    n = _normals_at([PI / 2 - 1e-2, PI / 2 + 1e-2, 0.3], ld)
    X = jnp.zeros_like(n)
    grads2(lambda p, x, nn: PointLight(p, 2.0, (0.5, 0.1, 1.0)).irradiance(x, nn), P, X, n)
    n0 = _normals_at([PI / 2], ld)  # exactly on the horizon
    assert all_finite(jax.grad(lambda p: PointLight(p).irradiance(X[:1], n0)[0])(P))


FALLOFFS = {
    "power_e2": lambda ax: PowerFalloff(ax, 2.0),
    "power_e0.5": lambda ax: PowerFalloff(ax, 0.5),
    "power_cut": lambda ax: PowerFalloff(ax, 1.0, cos_cutoff=0.6, softness=0.2),
    "mitsuba": lambda ax: BeamFalloff(ax, 0.3, 0.9, corner=0.05),
    "pbrt": lambda ax: BeamFalloff(ax, 0.3, 0.9, profile="pbrt"),
}


# angles θ between S and -l away from each profile's kinks (power_cut: cos θ = 0.6, 0.8;
# mitsuba: θ = 0.25, 0.35, 0.85, 0.95; pbrt: 0.3, 0.9) but inside its smooth transitions
FALLOFF_THETAS = [0.1, 0.31, 0.33, 0.6, 0.75, 0.87, 0.88, 0.93, PI / 2 - 1e-2, PI / 2 + 1e-2]


@pytest.mark.parametrize("name", list(FALLOFFS))
def test_falloff_check_grads(x64, name):
    """Each profile by itself and inside a PointLight (w.r.t. position, axis and points)."""
    th = np.array(FALLOFF_THETAS)
    X = 2.0 * jnp.asarray(np.stack([np.sin(th), 0 * th, np.cos(th)], -1))
    n = jnp.broadcast_to(jnp.asarray([0.0, 0.0, -1.0]), X.shape)
    make = FALLOFFS[name]

    def f(p, ax, x):
        return jnp.concatenate([make(ax)(L.to_light(p, x)[0]), PointLight(p, 1.0, falloff=make(ax)).irradiance(x, n)])

    grads2(f, jnp.zeros(3), jnp.asarray([0.0, 0.0, 1.0]), X)


def test_beam_falloff_inside_sphere_light(x64):
    """BeamFalloff inside a SphereLight (PowerFalloff is covered by test_sphere_light_check_grads)."""
    th = np.array(FALLOFF_THETAS[1:8])
    X = 2.0 * jnp.asarray(np.stack([np.sin(th), 0 * th, np.cos(th)], -1))
    n = jnp.broadcast_to(jnp.asarray([0.1, 0.0, -1.0]), X.shape)
    f = lambda p, ax, rad: SphereLight(p, rad, 1.0, falloff=BeamFalloff(ax, 0.3, 0.9, corner=0.05)).irradiance(X, n)
    grads2(f, jnp.zeros(3), jnp.asarray([0.0, 0.0, 1.0]), jnp.float64(0.3))


def test_power_falloff_fractional_exponent_near_zero(x64):
    """e ∈ (0, 1): the slope e·c^(e-1) grows as -l·S → 0 but stays finite; exactly 0 at c = 0."""
    c = jnp.asarray([1e-2, 3e-3, 0.5])
    l = jnp.stack([-jnp.sqrt(1 - c * c), 0 * c, -c], -1)
    f = lambda ll, ee: PowerFalloff([0, 0, 1.0], ee)(ll)
    for e in [0.3, 0.5, 0.9]:
        grads2(f, l, jnp.float64(e))
    l0 = jnp.asarray([[-1.0, 0.0, 0.0]])
    g = jax.jit(jax.grad(lambda ll, ee: f(ll, ee)[0], argnums=(0, 1)))
    for e in [0.3, 0.5, 0.9]:
        assert all_finite(g(l0, jnp.float64(e)))


def test_falloff_profiles_values(x64):
    S = [0.0, 0.0, 2.0]  # not unit: normalised
    th = np.array([0.0, 0.2, 0.3 + 0.06, 0.6, 0.9 - 0.06, 0.95, 1.5])
    l = -np.stack([np.sin(th), 0 * th, np.cos(th)], -1)
    mits = BeamFalloff(S, 0.3, 0.9)(jnp.asarray(l))
    np.testing.assert_allclose(mits, np.clip((0.9 - th) / 0.6, 0, 1), atol=1e-12)  # outside the corners: linear in θ
    pb = BeamFalloff(S, 0.3, 0.9, profile="pbrt")(jnp.asarray(l))
    tt = np.clip((np.cos(th) - np.cos(0.9)) / (np.cos(0.3) - np.cos(0.9)), 0, 1)
    np.testing.assert_allclose(pb, tt * tt * (3 - 2 * tt), atol=1e-12)
    pw = PowerFalloff(S, 3.0)(jnp.asarray(l))
    np.testing.assert_allclose(pw, np.cos(th) ** 3, atol=1e-12)
    # the rounded corner is C1 and stays within the clip's range
    fine = np.linspace(0.2, 1.0, 801)
    lf = -np.stack([np.sin(fine), 0 * fine, np.cos(fine)], -1)
    v = np.asarray(BeamFalloff(S, 0.3, 0.9)(jnp.asarray(lf)))
    assert v.min() >= 0 and v.max() <= 1 and np.max(np.abs(np.diff(v, 2))) < 1e-3
