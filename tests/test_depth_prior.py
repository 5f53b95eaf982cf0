"""The partial-depth prior (``depth_prior``: sparse known depths with weights) from the config to
the fit and the report, and λ annealing (``loss.anneal_lambda``)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from sfs_jax.config import ConfigError, config_from_dict, load_config
from sfs_jax.fitting import fit_scene
from sfs_jax.fitting.depth_prior import attach_depth_prior
from sfs_jax.fitting.metrics import metrics
from sfs_jax.fitting.problem import build_problem
from sfs_jax.fitting.pyramid import crop_to_mask, pyramid
from sfs_jax.fitting.stages import default_stages
from sfs_jax.fitting.start import truth_start
from sfs_jax.preprocess import downsample, downsample_known_depth
from sfs_jax.scene import DataError
from sfs_jax.synthetic import make_scene


@pytest.fixture(scope="module")
def sphere16():
    return make_scene("sphere", size=16, num_lights=4, albedo="blobs")


def _with_known(scene, every: int = 3, weight=None):
    """The scene with every ``every``-th mask pixel's true depth known."""
    m = scene.mask
    idx = np.flatnonzero(m)[::every]
    kd = np.full(m.shape, np.nan, np.float32)
    kd.flat[idx] = scene.truth.depth.flat[idx]
    return dataclasses.replace(scene, known_depth=kd, known_weight=weight)


# --------------------------------------------------------------------------- config


@pytest.mark.parametrize(
    "raw, needle",
    [
        ({"depth_prior": {"weight": 1.0}}, "exactly one of path"),
        ({"depth_prior": {"path": "a.npy", "fraction": 0.1}}, "exactly one of path"),
        ({"depth_prior": {"fraction": 0.1, "weights": "w.npy"}}, "weights goes with depth_prior.path"),
        ({"depth_prior": {"path": "a.npy", "noise": 0.1}}, "noise applies to fraction"),
        ({"depth_prior": {"fraction": 1.5}}, "depth_prior.fraction"),
        ({"depth_prior": {"fraction": 0.1, "weight": -1.0}}, "depth_prior.weight"),
        ({"depth_prior": {"fractoin": 0.1}}, "unknown key 'depth_prior.fractoin'"),
        ({"loss": {"anneal_lambda": [0.1, 1.0]}}, "non-increasing"),
        ({"loss": {"anneal_lambda": [1.0, -0.1]}}, ">= 0"),
        ({"loss": {"anneal_lambda": [0.0]}}, "start above 0"),
        ({"loss": {"anneal_lambda": []}}, "at least one value"),
        ({"loss": {"anneal_lambda": [1.0, 0.1], "anneal_eta": [0.1, 0.05, 0.02]}}, "same length"),
        ({"loss": {"anneal_lambda": [1.0, 0.1]}, "fit": {"stages": [{"free": ["depth"]}]}}, "remove fit.stages"),
        ({"loss": {"anneal_lamda": [1.0]}}, "unknown key 'loss.anneal_lamda'"),
    ],
)
def test_bad_config_is_one_line(raw, needle):
    with pytest.raises(ConfigError) as e:
        config_from_dict(raw, "run.yaml")
    assert needle in str(e.value) and "\n" not in str(e.value)


def test_depth_prior_paths_are_relative_to_the_config(tmp_path):
    (tmp_path / "sub").mkdir()
    np.save(tmp_path / "sub" / "z.npy", np.ones((4, 4)))
    (tmp_path / "sub" / "run.yaml").write_text("depth_prior: {path: z.npy, weight: 3.0}\n")
    cfg = load_config(tmp_path / "sub" / "run.yaml")
    assert cfg.depth_prior.path == str((tmp_path / "sub" / "z.npy").resolve()) and cfg.depth_prior.weight == 3.0
    # the resolved config (what config.yaml of a run holds) validates again
    assert config_from_dict(cfg.model_dump(mode="json")).depth_prior == cfg.depth_prior


# --------------------------------------------------------------------------- reading the known depths


def test_file_errors_are_one_line(tmp_path, sphere16):
    h, w = sphere16.shape

    def attach(path, scene=sphere16, **kw):
        return attach_depth_prior(scene, config_from_dict({"depth_prior": {"path": str(path), **kw}}))

    def fails(needle, *args, **kw):
        with pytest.raises(DataError) as e:
            attach(*args, **kw)
        assert needle in str(e.value) and "\n" not in str(e.value), str(e.value)

    fails("not found", tmp_path / "missing.npy")
    np.save(tmp_path / "small.npy", np.ones((h - 2, w)))
    fails("differs from the images' (16x16)", tmp_path / "small.npy")
    half = downsample(sphere16, 2)
    fails("before data.downsample 2", tmp_path / "small.npy", scene=half)
    np.save(tmp_path / "nan.npy", np.full((h, w), np.nan))
    fails("no usable known depth inside the mask (all NaN or 0)", tmp_path / "nan.npy")
    outside = np.where(sphere16.mask, np.nan, 4.0)
    np.save(tmp_path / "outside.npy", outside)
    fails("outside the mask", tmp_path / "outside.npy")
    np.save(tmp_path / "neg.npy", np.where(sphere16.mask, -1.0, np.nan))
    fails("negative or infinite", tmp_path / "neg.npy")
    np.save(tmp_path / "z.npy", np.where(sphere16.mask, sphere16.truth.depth, np.nan))
    np.save(tmp_path / "wneg.npy", -np.ones((h, w)))
    fails("negative or not finite", tmp_path / "z.npy", weights=str(tmp_path / "wneg.npy"))
    np.save(tmp_path / "wsmall.npy", np.ones((4, 4)))
    fails("one weight per pixel", tmp_path / "z.npy", weights=str(tmp_path / "wsmall.npy"))
    (tmp_path / "text.npy").write_text("not numpy")
    fails("not a readable .npy", tmp_path / "text.npy")
    # fraction needs ground truth
    loaded = dataclasses.replace(sphere16, truth=dataclasses.replace(sphere16.truth, depth=None))
    with pytest.raises(DataError, match="give depth_prior.path"):
        attach_depth_prior(loaded, config_from_dict({"depth_prior": {"fraction": 0.1}}))


def test_file_at_full_resolution_follows_data_downsample(tmp_path, sphere16):
    """A sensor map at the files' resolution (0 = unknown) is block-averaged as data.downsample
    did the images; a map already at the fit's resolution is taken as it is."""
    rng = np.random.default_rng(0)
    z = np.where(rng.random(sphere16.shape) < 0.3, sphere16.truth.depth, 0.0)
    wts = rng.uniform(0.5, 2.0, sphere16.shape)
    np.save(tmp_path / "z.npy", z)
    np.save(tmp_path / "w.npy", wts)
    cfg = config_from_dict({"depth_prior": {"path": str(tmp_path / "z.npy"), "weights": str(tmp_path / "w.npy")}})
    full = attach_depth_prior(sphere16, cfg)
    np.testing.assert_array_equal(np.isfinite(full.known_depth), z > 0)
    half = attach_depth_prior(downsample(sphere16, 2), cfg)
    ref_z, ref_w = downsample_known_depth(np.where(z > 0, z, np.nan), np.where(z > 0, wts, 0.0), 2)
    np.testing.assert_array_equal(half.known_depth, ref_z)
    np.testing.assert_array_equal(half.known_weight, ref_w)
    # the same as attaching first and downsampling the scene after
    np.testing.assert_array_equal(downsample(full, 2).known_depth, ref_z)
    assert half.meta["depth_prior"]["weight"] == 100.0


def test_fraction_samples_the_truth(sphere16):
    cfg = config_from_dict({"depth_prior": {"fraction": 0.1, "seed": 3}})
    s = attach_depth_prior(sphere16, cfg)
    known = np.isfinite(s.known_depth)
    assert known.sum() == round(0.1 * sphere16.mask.sum()) and not np.any(known & ~sphere16.mask)
    np.testing.assert_array_equal(s.known_depth[known], sphere16.truth.depth[known])
    noisy = attach_depth_prior(sphere16, config_from_dict({"depth_prior": {"fraction": 0.1, "seed": 3, "noise": 0.01}}))
    np.testing.assert_array_equal(np.isfinite(noisy.known_depth), known)
    assert 0 < np.std(noisy.known_depth[known] - sphere16.truth.depth[known]) < 0.03
    # a scene that already carries known depths keeps them
    assert attach_depth_prior(s, config_from_dict({"depth_prior": {"fraction": 0.5}})) is s


# --------------------------------------------------------------------------- scene transforms


def test_downsample_averages_the_known_entries_of_each_block():
    kd = np.full((4, 4), np.nan)
    kd[0, 0], kd[0, 1], kd[3, 3] = 2.0, 4.0, 5.0
    w = np.zeros((4, 4))
    w[0, 0], w[0, 1], w[3, 3] = 1.0, 3.0, 2.0
    z, wt = downsample_known_depth(kd, w, 2)
    np.testing.assert_allclose(z, [[3.5, np.nan], [np.nan, 5.0]])  # (1·2 + 3·4)/4
    np.testing.assert_allclose(wt, [[1.0, 0.0], [0.0, 0.5]])  # the block's weight sum / 4
    z1, wt1 = downsample_known_depth(kd, None, 2)
    np.testing.assert_allclose(z1, [[3.0, np.nan], [np.nan, 5.0]])
    np.testing.assert_allclose(wt1, [[0.5, 0.0], [0.0, 0.25]])


def test_crop_and_pyramid_carry_the_known_depths():
    sc = make_scene("sphere", size=32, num_lights=4)
    # a small object in a big frame: the crop cuts a lot
    big = dataclasses.replace(sc, mask=sc.mask & (np.arange(32)[None, :] < 20) & (np.arange(32)[:, None] > 6))
    s = _with_known(big, every=2, weight=np.full(big.shape, 2.0, np.float32))
    cut, (rows, cols) = crop_to_mask(s)
    assert cut.known_depth.shape == cut.shape == cut.known_weight.shape
    np.testing.assert_array_equal(cut.known_depth, s.known_depth[rows, cols])
    np.testing.assert_array_equal(cut.known_depth_weights(), s.known_depth_weights()[rows, cols])
    assert np.sum(cut.known_depth_weights()) == np.sum(s.known_depth_weights())
    whole, _ = crop_to_mask(_with_known(sc, every=2))
    levels = pyramid(whole, 2)
    assert len(levels) == 3
    for lv in levels:
        assert lv.known_depth.shape == lv.shape and np.any(lv.known_depth_weights() > 0)
    # total prior weight falls with the pixel count, as the data term's does
    assert np.sum(levels[1].known_depth_weights()) == pytest.approx(np.sum(whole.known_depth_weights()) / 4, rel=0.3)


def test_problem_holds_the_prior_without_nans():
    from sfs_jax.model.camera import OrthographicCamera

    cam = OrthographicCamera(2.6 / 16, 7.5, 7.5)
    sc = make_scene("sphere", size=16, num_lights=4, light_type="directional", camera=cam)
    cfg = config_from_dict({"fit": {"init": "truth"}})
    template = truth_start(sc, cfg)
    plain = build_problem(sc, cfg, template, ("depth",))
    assert plain.known_depth is None and plain.gauge_depth
    s = _with_known(sc)
    prob = build_problem(s, cfg, template, ("depth",))
    kd, kw = np.asarray(prob.known_depth), np.asarray(prob.known_weight)
    assert np.all(np.isfinite(kd)) and np.all(kw[~np.isfinite(s.known_depth)] == 0)
    assert np.sum(kw > 0) == np.sum(np.isfinite(s.known_depth))
    # the known depths fix the offset an orthographic camera does not observe: no gauge residual
    assert not prob.gauge_depth
    from sfs_jax.energy import prior_terms

    kinds = [k for k, _ in prior_terms(template, prob, ("depth",))]
    assert kinds == ["pixel"]


# --------------------------------------------------------------------------- the fit


def _scale_fit(scene, init_depth=None, prior=None, init_scale=None):
    raw = {"fit": {"max_steps": 30, "multigrid": 0}, "loss": {"data": "l2"}}
    if init_depth is not None:
        raw["fit"]["init_depth"] = init_depth
    if prior is not None:
        raw["depth_prior"] = prior
    if init_scale is not None:
        # the energy alone: start at the truth × init_scale (no start alignment)
        raw["fit"]["init"] = "truth"
        start = attach_depth_prior(scene, config_from_dict(raw))
        start = dataclasses.replace(
            start, truth=dataclasses.replace(start.truth, depth=(init_scale * scene.truth.depth).astype(np.float32))
        )
        res = fit_scene(start, config_from_dict(raw), log=None)
        return metrics(scene, res.depth, res.normals, res.albedo), res
    res = fit_scene(scene, config_from_dict(raw), log=None)
    return res.metrics, res


def test_known_depths_fix_the_scale_directional_lights_do_not_observe():
    """Pinhole camera, directional lights: scaling the depth map changes no image, so the fit
    keeps whatever scale it starts from.  From a start 25 % too far (fit.init_depth) the plain
    fit ends 25 % off in depth; known depths at 1 % of the pixels (3 of 316) bring it to the
    true scale.  The prior's energy term does it alone too: from the truth × 1.2 (no start
    alignment) the plain fit stays 20 % off and the prior's fit lands on the truth."""
    sc = make_scene("sphere", size=24, num_lights=6, light_type="directional", albedo="blobs")
    zmed = float(np.median(sc.truth.depth[sc.mask]))
    prior = {"fraction": 0.01}
    plain, _ = _scale_fit(sc, init_depth=1.25 * zmed)
    known, res = _scale_fit(sc, init_depth=1.25 * zmed, prior=prior)
    # both reproduce the images (the normals are right either way) ...
    assert plain["model_mean_angular_error_deg"] < 0.05 and known["model_mean_angular_error_deg"] < 0.05
    # ... but only the prior fixes the depth scale
    assert plain["depth_rel_rmse"] > 0.2
    assert known["depth_rel_rmse"] < 1e-3, known
    assert res.depth_prior["known_depths"] == 3 and res.depth_prior["rmse"] < 1e-2
    assert res.init["depth_prior_alignment"]["scale"] == pytest.approx(0.8, rel=0.02)

    plain_e, _ = _scale_fit(sc, init_scale=1.2)
    known_e, res_e = _scale_fit(sc, init_scale=1.2, prior=prior)
    assert plain_e["depth_rel_rmse"] > 0.15
    assert known_e["depth_rel_rmse"] < 1e-3, known_e
    assert res_e.depth_prior["start_rmse"] > 0.5 and res_e.depth_prior["rmse"] < 1e-2


def test_report_says_how_the_prior_was_used(tmp_path, sphere16):
    from sfs_jax.outputs import build_report

    cfg = config_from_dict({"fit": {"refine": False}, "depth_prior": {"fraction": 0.05}})
    res = fit_scene(sphere16, cfg, log=None)
    rep = json.loads(json.dumps(build_report(res, sphere16)))
    dp = rep["depth_prior"]
    assert dp["known_depths"] == round(0.05 * sphere16.mask.sum()) and dp["weight"] == 100.0
    assert dp["rmse"] >= 0 and "fraction" in dp["source"]
    plain = fit_scene(sphere16, config_from_dict({"fit": {"refine": False}}), log=None)
    assert "depth_prior" not in build_report(plain, sphere16)


# --------------------------------------------------------------------------- λ annealing


def test_anneal_lambda_generates_graduated_stages():
    l2 = default_stages(config_from_dict({"loss": {"data": "l2", "anneal_lambda": [1.0, 0.1, 0.01]}}))
    assert [s.name for s in l2] == ["l2_0", "l2_1", "l2_2"]
    assert [s.lambda_albedo for s in l2] == [1.0, 0.1, 0.01] and {s.loss for s in l2} == {"l2"}
    gm = default_stages(
        config_from_dict(
            {
                "loss": {"anneal_lambda": [1.0, 0.1], "anneal_eta": [0.2, 0.05], "lambda_specular": 0.5},
                "model": {"reflectance": "blinn_phong"},
            }
        )
    )
    assert [(s.name, s.loss, s.eta, s.lambda_albedo) for s in gm] == [
        ("l2", "l2", None, 1.0),
        ("robust0", "geman_mcclure", 0.2, 1.0),
        ("robust1", "geman_mcclure", 0.05, 0.1),
    ]
    # the specular prior is annealed by the same factors from loss.lambda_specular
    assert [s.lambda_specular for s in gm] == pytest.approx([0.5, 0.5, 0.05])
    one = default_stages(config_from_dict({"loss": {"anneal_lambda": [0.3], "eta": 0.1}}))
    assert [(s.name, s.eta, s.lambda_albedo, s.lambda_specular) for s in one] == [
        ("l2", None, 0.3, None),
        ("robust", 0.1, 0.3, None),
    ]
    # without the key, the stages are as before
    assert [s.lambda_albedo for s in default_stages(config_from_dict({}))] == [None, None]


def test_a_fit_with_anneal_lambda_runs_through(sphere16):
    cfg = config_from_dict(
        {"loss": {"data": "l2", "anneal_lambda": [1.0, 0.1, 0.01]}, "fit": {"max_steps": 10, "multigrid": 0}}
    )
    res = fit_scene(sphere16, cfg, log=None)
    assert [r.name for r in res.stages] == ["l2_0", "l2_1", "l2_2"]
    assert all(r.steps > 0 for r in res.stages)
    assert np.all(np.isfinite(res.depth[sphere16.mask]))
    # the albedo prior fades: the last stage fits the blobs' edges better than the first
    assert res.stages[-1].cost < res.stages[0].cost
    assert res.metrics["model_mean_angular_error_deg"] < 1.0, res.metrics
