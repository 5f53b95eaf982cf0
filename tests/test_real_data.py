"""The fitter on real data (``../shared/data``, skipped where absent): the least-squares
baseline through the fitter's own path reproduces the DiLiGenT integrity figure, and the LM fit
on downsampled captures and renders reaches bounds measured with ``benchmarks/real_data.py``
(the full-resolution figures are in benchmarks/results/real_data.json)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import REPO, shared_data_dir

from sfs_jax.config import config_from_dict
from sfs_jax.fitting import fit_scene
from sfs_jax.io.load import load_scene

pytestmark = pytest.mark.shared_data


def _cfg(data: dict, **sections):
    return config_from_dict({"data": data, **sections})


def test_diligent_ball_least_squares_baseline():
    """fit.refine: false is Woodham least squares on the 16-bit images: 4.29° mean error on
    the ball (the loader's integrity figure; the published one is 4.10°)."""
    cfg = _cfg({"format": "diligent", "path": str(shared_data_dir("diligent", "ballPNG"))}, fit={"refine": False})
    scene = load_scene(cfg)
    res = fit_scene(scene, cfg, log=None)
    err = res.metrics["mean_angular_error_deg"]
    assert abs(err - 4.29) < 0.05, err
    # the result is on the whole image grid (the fit runs on the mask's bounding box)
    assert res.normals.shape == scene.shape + (3,) and res.depth.shape == scene.shape
    assert np.all(np.isfinite(res.depth[scene.mask])) and np.all(res.depth[scene.mask] > 0)


@pytest.fixture(scope="module")
def mitsuba_sphere_point():
    """The Mitsuba sphere under 8 point lights at 64x64 (downsample 2)."""
    data = {"format": "mitsuba", "path": str(shared_data_dir("mitsuba_dev", "sphere_point_diffuse")), "downsample": 2}
    return data, load_scene(_cfg(data))


def test_mitsuba_sphere_point_fit_beats_least_squares(mitsuba_sphere_point):
    """An independent renderer's images: the L2 fit from the near-light least-squares start
    gets the normals to within 1° and below the start (measured at 64x64: 0.79° vs 1.33°)."""
    data, scene = mitsuba_sphere_point
    at = {"init_depth": 5.0}  # the distance the renderer placed the sphere at (scene.json args.cam_dist)
    base = fit_scene(scene, _cfg(data, fit={**at, "refine": False}), log=None)
    cfg = _cfg(data, loss={"data": "l2"}, fit={**at, "max_steps": 40})
    res = fit_scene(scene, cfg, log=None)
    ls, fit = base.metrics["mean_angular_error_deg"], res.metrics["mean_angular_error_deg"]
    assert fit <= 1.0 and fit < ls, (fit, ls)
    assert np.all(np.isfinite(res.depth[scene.mask])) and np.all(np.isfinite(res.albedo[scene.mask]))


@pytest.mark.parametrize("config", ["uw_cat.yaml"])  # the UW and DiLiGenT configs share the prior; one keeps it fast
def test_shipped_real_data_config_makes_an_albedo_runaway_cost_more_than_the_data_can_save(config):
    """The robust stage's data cost is bounded (Geman-McClure: at most 1 per image and channel),
    so a pixel whose residuals are all outliers feels no pull on its albedo: on the UW cat and owl
    (downsample 2) a few albedos ran away to ~1e25 and the metrics went inf.  The shipped configs'
    weak albedo prior must make such a runaway cost more than the data term could ever save at
    that pixel (checked on the energy at the least-squares start, downsample 4; no LM solve)."""
    from sfs_jax.config import load_config
    from sfs_jax.energy import energy
    from sfs_jax.fitting.light_model import model_lights
    from sfs_jax.fitting.problem import build_problem, image_scale
    from sfs_jax.fitting.pyramid import crop_to_mask
    from sfs_jax.fitting.stages import default_stages, with_stage_loss
    from sfs_jax.fitting.start import initial_params

    shared_data_dir()
    cfg = load_config(REPO / "configs" / "fit" / config, ["data.downsample=4"])
    scene, _ = crop_to_mask(load_scene(cfg))
    lights = model_lights(scene.lights, cfg.model.light, cfg.model.light_radius_init)
    template, _ = initial_params(scene, cfg, lights)
    robust = [s for s in default_stages(cfg) if s.loss == "geman_mcclure"][-1]
    problem = build_problem(scene, cfg, template, robust.free)
    problem = with_stage_loss(problem, robust, cfg, image_scale(scene))
    raw = {n: problem.init_raw[n] for n in robust.free}  # (the depth as the problem holds it)
    v, u = (int(np.median(x)) for x in np.nonzero(scene.mask))  # a pixel inside the object
    assert scene.mask[v, u]
    runaway = dict(raw, albedo=raw["albedo"].at[v, u].add(np.log(1e6)))
    channels = scene.images.shape[-1] if scene.images.ndim == 4 else 1
    most_data_can_save = scene.num_images * channels
    rise = float(energy(runaway, problem) - energy(raw, problem))
    assert rise > most_data_can_save, (rise, most_data_can_save)


def test_diligent_ball_calibrated_response_lowers_least_squares_error():
    """configs/fit/diligent_ball.yaml's data.gamma (the ball's own exponent from its mask-fitted
    sphere, not Normal_gt) lowers least squares at downsample 4: measured 2.21° against 2.85°
    with the files as stored.  (2.50° and 3.11° before 620d1b3: the specular-compensated start
    now stops where a round explains the images worse, here after the first round, whose
    residual 14.4 rose to 20.3 in the second.)"""
    from sfs_jax.config import load_config

    shared_data_dir("diligent", "ballPNG")
    errs = {}
    for name, extra in (("gamma", []), ("linear", ["data.gamma=null"])):
        cfg = load_config(
            REPO / "configs" / "fit" / "diligent_ball.yaml", ["data.downsample=4", "fit.refine=false", *extra]
        )
        errs[name] = fit_scene(load_scene(cfg), cfg, log=None).metrics["mean_angular_error_deg"]
    assert errs["gamma"] < 2.4 and errs["linear"] - errs["gamma"] > 0.4, errs


#: measured 3.63° at downsample 4 (least squares through the same config 6.37°, Lambertian
#: Woodham 5.59°; the Lambertian fit 3.95°)
BOUND_UW_GRAY_DS4 = 3.8


@pytest.mark.slow
def test_uw_gray_shipped_config_beats_least_squares():
    """configs/fit/uw_gray.yaml (Blinn–Phong, coarse to fine) at downsample 4 against the sphere
    fitted to the mask: below least squares and within the bound measured at this size
    (benchmarks/real_data.py measures 512x340 and 256x170; the target there is 4°)."""
    from sfs_jax.config import load_config

    shared_data_dir("uw_psm")
    cfg = load_config(REPO / "configs" / "fit" / "uw_gray.yaml", ["data.downsample=4"])
    scene = load_scene(cfg)
    base = fit_scene(
        scene,
        load_config(REPO / "configs" / "fit" / "uw_gray.yaml", ["data.downsample=4", "fit.refine=false"]),
        log=None,
    )
    res = fit_scene(scene, cfg, log=None)
    ls, fit = base.metrics["mean_angular_error_deg"], res.metrics["mean_angular_error_deg"]
    assert res.model["reflectance"] == "blinn_phong"
    assert fit < ls and fit <= BOUND_UW_GRAY_DS4, (fit, ls)
    assert np.all(np.isfinite(res.depth[scene.mask])) and np.all(np.isfinite(res.albedo[scene.mask]))
