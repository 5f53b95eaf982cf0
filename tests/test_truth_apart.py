"""Ground truth never enters a fit: a capture's files alone give the same fit, bitwise.

Each Mitsuba dev scene is fitted twice: from its folder as rendered (truth files beside the
images) and from a folder that holds only what a capture has (``images.npy``, ``mask.npy``,
``scene.json``).  Depth, albedo and lights must be identical; only the metrics may differ.  The
working distance, which the fit once took from the true depth, is estimated from the images.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest
from conftest import shared_data_dir

from sfs_jax.config import config_from_dict
from sfs_jax.fitting import fit_scene
from sfs_jax.fitting.distance import (
    estimate_working_distance,
    least_squares_residual,
    working_distance,
)
from sfs_jax.fitting.light_model import model_lights
from sfs_jax.fitting.pyramid import crop_to_mask
from sfs_jax.fitting.start import start_distance
from sfs_jax.io.load import load_scene
from sfs_jax.io.mitsuba import load_mitsuba
from sfs_jax.outputs import build_report
from sfs_jax.synthetic import make_scene

DEV_SCENES = (
    "sphere_point_diffuse",
    "heightfield_point_diffuse",
    "sphere_area_r0.3",
    "sphere_spot_narrow",
    "heightfield_spot_diffuse",
    "torus_point_diffuse",
    "heightfield_interreflection",
)
CAPTURE_FILES = ("images.npy", "mask.npy", "scene.json")


def capture_only(src, tmp_path):
    """A folder with links to the files a capture has, and nothing of the renderer's truth."""
    dst = tmp_path / src.name
    dst.mkdir()
    for name in CAPTURE_FILES:
        (dst / name).symlink_to(src / name)
    return dst


def _cfg(path, **fit):
    return config_from_dict(
        {
            "data": {"format": "mitsuba", "path": str(path), "downsample": 4},
            "fit": {"max_steps": 6, **fit},
            "loss": {"data": "l2"},
        }
    )


def _assert_same_fit(a, b):
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.albedo, b.albedo)
    for x, y in zip(jax.tree.leaves(a.params.lights), jax.tree.leaves(b.params.lights)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    untimed = lambda wd: {
        **wd,
        "trials": [
            {k: v for k, v in t.items() if not k.endswith("_s")}  # noqa: E731
            for t in wd.get("trials", [])
        ],
    }
    assert untimed(a.init["working_distance"]) == untimed(b.init["working_distance"])


@pytest.mark.slow
@pytest.mark.shared_data
@pytest.mark.parametrize("name", DEV_SCENES)
def test_dev_scene_fit_is_identical_without_its_truth_files(name, tmp_path):
    src = shared_data_dir("mitsuba_dev", name)
    with_truth = fit_scene(load_scene(_cfg(src)), _cfg(src), log=None)
    bare_cfg = _cfg(capture_only(src, tmp_path))
    bare_scene = load_scene(bare_cfg)
    assert all(v is None for v in vars(bare_scene.truth).values())
    bare = fit_scene(bare_scene, bare_cfg, log=None)
    _assert_same_fit(with_truth, bare)
    assert "mean_angular_error_deg" in with_truth.metrics and "mean_angular_error_deg" not in bare.metrics
    assert with_truth.init["working_distance"]["source"] == "estimated"


def test_synthetic_fit_is_identical_without_truth():
    """The generator's scenes carry their truth in Scene.truth: a fit of the scene and of its
    inputs alone are the same fit."""
    cfg = config_from_dict({"data": {"size": 24}, "fit": {"max_steps": 5}})
    scene = make_scene(size=24)
    a = fit_scene(scene, cfg, log=None)
    b = fit_scene(scene.inputs(), cfg, log=None)
    _assert_same_fit(a, b)
    assert a.metrics["mean_angular_error_deg"] < 5 and "mean_angular_error_deg" not in b.metrics


def test_initial_params_refuses_a_scene_with_truth():
    from sfs_jax.fitting.start import initial_params

    scene = make_scene(size=16)
    cfg = config_from_dict({"data": {"size": 16}})
    with pytest.raises(ValueError, match="inputs only"):
        initial_params(scene, cfg, scene.lights)


def test_truth_opt_ins_are_named_in_the_report():
    scene = make_scene(size=16)
    cfg = config_from_dict(
        {"data": {"size": 16}, "fit": {"init": "truth", "max_steps": 3}, "depth_prior": {"fraction": 0.1}}
    )
    res = fit_scene(scene, cfg, log=None)
    report = build_report(res, scene)
    assert report["start"]["truth_inputs"] == ["depth_prior.fraction", "fit.init: truth"]
    assert report["depth_prior"]["truth_derived"] is True


@pytest.mark.shared_data
def test_mitsuba_loader_reads_renderer_maps_only_when_asked():
    src = shared_data_dir("mitsuba_dev", "heightfield_point_diffuse")
    plain = load_mitsuba(src)
    assert plain.valid.all() or np.array_equal(plain.valid, np.broadcast_to(plain.mask, plain.valid.shape))
    assert "truth_inputs" not in plain.meta
    asked = load_mitsuba(src, use_shadow_mask=True, full_coverage_only=True)
    assert asked.meta["truth_inputs"] == ["shadow.npy (valid)", "coverage.npy (valid)"]
    assert asked.valid.sum() < plain.valid.sum()
    cfg = config_from_dict({"data": {"format": "mitsuba", "path": str(src), "truth_shadow_mask": True}})
    assert load_scene(cfg).meta["truth_inputs"] == ["shadow.npy (valid)"]


def test_truth_options_are_mitsuba_only():
    with pytest.raises(Exception, match="format mitsuba only"):
        config_from_dict({"data": {"format": "synthetic", "truth_shadow_mask": True}})


# --------------------------------------------------------------------------- working distance


def test_working_distance_sources():
    scene = make_scene(size=16)
    cfg = config_from_dict({"data": {"size": 16, "working_distance": 4.0}})
    assert working_distance(scene.inputs(), cfg, scene.lights) == {
        "value": 4.0,
        "source": "config",
        "key": "data.working_distance",
    }
    d = make_scene(size=16, light_type="directional")
    cfg = config_from_dict({"data": {"size": 16}})
    assert working_distance(d.inputs(), cfg, d.lights)["source"].startswith("default")


def test_least_squares_residual_is_finite_and_smallest_near_the_object():
    """The residual's minimum over z₀ lies within a factor 2 of the true distance (it is a
    start, refined by fits: :func:`sfs_jax.fitting.start.start_distance`)."""
    scene, _ = crop_to_mask(make_scene(size=32).inputs())
    est = estimate_working_distance(scene, scene.lights)
    z_true = 4.2  # the median depth of the generator's unit sphere at depth 5
    assert 0.5 * z_true < est["value"] < 2.0 * z_true
    assert np.isfinite(least_squares_residual(scene, scene.lights, 1e3))


@pytest.mark.slow
@pytest.mark.parametrize("light_distance", [2.0, 5.0, 10.0, 20.0])
def test_working_distance_estimate_on_synthetic_scenes(light_distance):
    """Lights 2–20 object radii from the unit sphere: the estimate within ±15 % of the truth."""
    scene = make_scene(size=48, light_distance=light_distance)
    cfg = config_from_dict({"data": {"size": 48, "light_distance": light_distance}})
    inputs, _ = crop_to_mask(scene.inputs())
    wd, _ = start_distance(inputs, cfg, model_lights(inputs.lights, "data"))
    z_true = float(np.median(scene.truth.depth[scene.mask]))
    assert wd["source"] == "estimated"
    assert abs(wd["value"] / z_true - 1) < 0.15, wd


@pytest.mark.slow
@pytest.mark.parametrize("factor", [0.5, 2.0])
def test_a_rough_working_distance_off_by_half_or_double_still_converges(factor):
    """data.working_distance ×0.5 or ×2 the object's distance: the trials around it find the
    basin, and the fit ends where the estimate's fit does."""
    scene = make_scene(size=48)
    cfg = config_from_dict({"data": {"size": 48, "working_distance": 5.0 * factor}, "fit": {"max_steps": 30}})
    res = fit_scene(scene, cfg, log=None)
    z_true = float(np.median(scene.truth.depth[scene.mask]))
    assert res.init["working_distance"]["given"] == 5.0 * factor
    assert abs(np.median(res.depth[scene.mask]) / z_true - 1) < 0.02
    assert res.metrics["mean_angular_error_deg"] < 1.0


@pytest.mark.slow
@pytest.mark.shared_data
@pytest.mark.parametrize(
    "name, light, max_error",
    [
        ("sphere_point_diffuse", "data", 0.5),
        ("heightfield_point_diffuse", "data", 0.5),
        ("sphere_area_r0.3", "sphere", 1.0),
        ("sphere_spot_narrow", "spot", 1.0),
    ],
)
def test_dev_scene_as_a_capture_comes(name, light, max_error, tmp_path):
    """Fitted from images, mask and scene.json alone with the default settings: the estimated
    working distance within ±15 % of the true median depth, and the normals within the target."""
    src = shared_data_dir("mitsuba_dev", name)
    cfg = config_from_dict(
        {"data": {"format": "mitsuba", "path": str(capture_only(src, tmp_path))}, "model": {"light": light}}
    )
    res = fit_scene(load_scene(cfg), cfg, log=None)
    truth = load_mitsuba(src)
    z_true = float(np.median(truth.truth.depth[truth.mask]))
    wd = res.init["working_distance"]
    assert wd["source"] == "estimated" and abs(wd["value"] / z_true - 1) < 0.15, wd
    err = np.degrees(np.arccos(np.clip(np.sum(res.normals * truth.truth.normals, -1), -1, 1)))[truth.mask]
    assert err.mean() <= max_error, err.mean()
