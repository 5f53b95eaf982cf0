"""When the structured LM stops (fit.ftol, fit.rtol): the cost test ends a noisy fit once its
steps stop lowering the cost, at the error the longer fit reaches, and leaves a noise-free fit
to the step test."""

from __future__ import annotations

import pytest

from sfs_jax.config import config_from_dict
from sfs_jax.fitting import fit_scene
from sfs_jax.synthetic import make_scene


def _fit(scene, ftol, **loss):
    cfg = config_from_dict(
        {"data": {"format": "synthetic", "size": scene.shape[0]}, "fit": {"ftol": ftol}, "loss": loss}
    )
    res = fit_scene(scene, cfg, log=None)
    return res, sum(s.steps for s in res.stages)


@pytest.mark.slow
def test_the_cost_test_ends_a_noisy_fit_sooner_at_the_same_error():
    sc = make_scene("heightfield", size=32, num_lights=8, albedo="blobs", noise=0.005)
    long, n_long = _fit(sc, 0.0)
    short, n_short = _fit(sc, 1e-4)
    e_long = long.metrics["mean_angular_error_deg"]
    e_short = short.metrics["mean_angular_error_deg"]
    print(f"\nftol 0: {n_long} steps {e_long:.4f}°; ftol 1e-4: {n_short} steps {e_short:.4f}°")
    assert n_short < n_long
    assert e_short <= 1.02 * e_long
    assert all(s.result == "successful" for s in short.stages)


def test_a_huge_ftol_stops_at_the_first_accepted_step():
    """ftol 0.9: any accepted step that does not cut the cost tenfold ends the stage."""
    sc = make_scene("sphere", size=16, num_lights=4, noise=0.01)
    res, n = _fit(sc, 0.9, data="l2")
    assert all(s.steps <= 3 for s in res.stages), [(s.name, s.steps) for s in res.stages]


def test_the_termination_norm_is_blind_to_pixels_outside_the_mask():
    """FittedRMS: zero-padding a grid (the bucket) or growing the crop around the mask changes
    neither the norm the step and residual tests take nor its value at the mask's pixels."""
    import jax.numpy as jnp
    import numpy as np

    from sfs_jax.solvers.structured.lm import FittedRMS

    rng = np.random.default_rng(0)
    mask = np.zeros((12, 10), bool)
    mask[2:9, 3:8] = True
    depth = np.where(mask, rng.normal(size=mask.shape), 0.0)
    albedo = np.where(mask[..., None], rng.normal(size=(*mask.shape, 3)), 0.0)
    light = rng.normal(size=(4, 3))
    residual = np.where(mask, rng.normal(size=(5, *mask.shape)), 0.0)
    tree = {"depth": depth, "albedo": albedo, "light": light, "r": residual}
    pad = {
        "depth": np.pad(depth, ((0, 20), (0, 14))),
        "albedo": np.pad(albedo, ((0, 20), (0, 14), (0, 0))),
        "light": light,
        "r": np.pad(residual, ((0, 0), (0, 20), (0, 14))),
    }
    a = float(FittedRMS(jnp.asarray(mask))(tree))
    b = float(FittedRMS(jnp.asarray(np.pad(mask, ((0, 20), (0, 14)))))(pad))
    squares = sum(np.sum(np.square(x)) for x in tree.values())
    count = mask.sum() * (1 + 3 + 5) + light.size
    assert a == pytest.approx(np.sqrt(squares / count), rel=1e-6)
    assert b == pytest.approx(a, rel=1e-6)
