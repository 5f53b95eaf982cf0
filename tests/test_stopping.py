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
