"""The albedo bound (``loss.albedo_bound``): a one-sided penalty that holds each albedo below
a multiple of the start's median albedo, so a pixel whose observations the robust loss has all
set aside cannot run to 1e25."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from sfs_jax.config import config_from_dict
from sfs_jax.energy import LossWeights, albedo_bound_residuals, residuals
from sfs_jax.fitting.driver import fit_inputs
from sfs_jax.fitting.problem import build_problem, log_albedo_cap
from sfs_jax.fitting.start import initial_params, truth_start
from sfs_jax.synthetic import make_scene


def _cfg(**loss):
    return config_from_dict(
        {
            "data": {"format": "synthetic", "size": 16, "light_type": "directional"},
            "model": {"light": "directional"},
            "fit": {"max_steps": 20, "init": "baseline"},
            "loss": loss,
        }
    )


def test_cap_is_the_bound_times_the_median_per_channel():
    mask = np.ones((4, 4), bool)
    mask[0] = False
    a = np.full((4, 4, 2), 0.5)
    a[..., 1] = 0.2
    a[0] = 100.0  # outside the mask: not counted
    cap = np.asarray(log_albedo_cap(a, mask, 20.0, jnp.float32))
    np.testing.assert_allclose(np.exp(cap), [10.0, 4.0], rtol=1e-6)
    assert log_albedo_cap(a, mask, None, jnp.float32) is None
    assert log_albedo_cap(np.float32(0.5), mask, 20.0, jnp.float32) is None  # a uniform albedo


def _problem(bound, dtype=np.float32):
    sc = make_scene("sphere", size=12, num_lights=4, light_type="directional", dtype=dtype)
    cfg = _cfg(albedo_bound=bound)
    tmpl = truth_start(sc, cfg)
    return sc, build_problem(sc.inputs(), cfg, tmpl, ("depth", "albedo"))


def test_residual_is_zero_below_the_cap_and_the_log_excess_above():
    sc, prob = _problem(20.0)
    cap = float(np.exp(prob.log_albedo_cap))
    m = np.asarray(sc.mask)
    a = np.where(m, 0.5 * cap, 1.0).astype(np.float32)
    assert float(jnp.max(jnp.abs(albedo_bound_residuals(jnp.asarray(a), prob, 3.0)))) == 0.0
    a[m] = 4.0 * cap
    r = np.asarray(albedo_bound_residuals(jnp.asarray(a), prob, 3.0))
    np.testing.assert_allclose(r[m], 3.0 * np.log(4.0), rtol=1e-5)
    assert (r[~m] == 0).all()
    assert np.isfinite(np.asarray(albedo_bound_residuals(jnp.zeros_like(jnp.asarray(a)), prob, 3.0))).all()


def test_energy_with_the_bound_active_has_exact_finite_gradients():
    """check_grads of the whole energy with the bound active on some pixels (above the cap),
    inactive on others, and at albedos near 0: no NaN anywhere."""
    with jax.enable_x64(True):
        sc, prob = _problem(20.0, np.float64)
        prob = eqx.tree_at(lambda p: p.loss, prob, LossWeights(eta=0.05, albedo_bound_weight=2.0, dtype=jnp.float64))
        assert "albedo_bound" in prob.loss.terms
        rng = np.random.default_rng(0)
        free = {n: prob.init_raw[n] for n in ("depth", "albedo")}
        cap = np.asarray(prob.log_albedo_cap)
        raw_a = np.asarray(free["albedo"]).copy()
        raw_a[3:6, 3:9] = cap + 1.5  # above the cap
        raw_a[7:9, 4:8] = -30.0  # albedo ~1e-13
        free = {
            "depth": free["depth"] + 1e-3 * jnp.asarray(rng.standard_normal(free["depth"].shape)),
            "albedo": jnp.asarray(raw_a + 1e-3 * rng.standard_normal(raw_a.shape)),
        }

        @jax.jit  # one compiled program, not thousands of op-by-op dispatches
        def e(free):
            return sum(jnp.sum(r * r) for r in residuals(free, prob))

        g = jax.grad(e)(free)
        assert all(np.isfinite(np.asarray(v)).all() for v in g.values())
        check_grads(e, (free,), order=2, modes=["fwd", "rev"], eps=1e-6, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("bound", [None, 20.0], ids=["unbounded", "bounded"])
def test_fit_holds_an_unobserved_albedo_below_the_bound(bound):
    """A patch whose every observation is flagged invalid (nothing observes it) started at 1000×
    the median albedo: unbounded, nothing pulls it back; with the default bound the fit ends with
    it at the cap, 20× the median, and the other pixels as they were."""
    sc = make_scene("sphere", size=16, num_lights=6, light_type="directional", albedo="blobs")
    valid = np.ones(sc.images.shape[:3], bool)
    valid[:, 6:9, 6:9] = False
    sc = dataclasses.replace(sc, valid=valid).inputs()
    cfg = _cfg(albedo_bound=bound)
    tmpl, _ = initial_params(sc, cfg, sc.lights, None)
    a = np.array(tmpl.material.albedo)
    med = np.median(a[np.asarray(sc.mask)])
    a[6:9, 6:9] = 1000.0 * med
    tmpl = eqx.tree_at(lambda p: p.material.albedo, tmpl, jnp.asarray(a))
    res = fit_inputs(sc, cfg, log=None, init_params=tmpl)
    fit_a = np.asarray(res.albedo)
    ratio = fit_a[6:9, 6:9].max() / np.median(fit_a[np.asarray(sc.mask)])
    if bound is None:
        assert ratio > 500
    else:
        assert ratio <= 20.0 * 1.01
        assert ratio >= 20.0 * 0.9  # held at the cap, not pulled to the median: a bound, not a prior
