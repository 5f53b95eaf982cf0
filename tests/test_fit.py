"""The fitter end to end on small synthetic scenes, and the gradients of its energy."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from sfs_jax.config import config_from_dict
from sfs_jax.energy import LossWeights, residuals
from sfs_jax.fitting import fit_scene
from sfs_jax.fitting.problem import build_problem
from sfs_jax.fitting.start import DISTANCE_TRIALS, initial_params, truth_start
from sfs_jax.scene import DataError
from sfs_jax.synthetic import OBJECT_DEPTH, make_scene


def _cfg(**sections):
    raw = {"data": {"size": 32}, "fit": {"max_steps": 30}, "loss": {"data": "l2"}}
    for k, v in sections.items():
        raw.setdefault(k, {}).update(v)
    return config_from_dict(raw)


@pytest.fixture(scope="module")
def sphere32():
    return make_scene(scene="sphere", size=32, num_lights=8, albedo="blobs")


def test_noise_free_point_light_fit_is_exact(sphere32):
    res = fit_scene(sphere32, _cfg(), log=None)
    m = res.metrics
    # a perfect fit reproduces the true depth map's own normals
    assert m["model_mean_angular_error_deg"] < 0.05
    assert m["depth_rel_rmse"] < 1e-3
    assert m["albedo_rel_error"] < 5e-3
    assert m["image_rmse"] < 1e-4
    assert res.model == {"light": "point", "reflectance": "lambert", "albedo": "per_pixel", "specular": None}
    assert np.all(np.isfinite(res.depth[sphere32.mask]))


def test_float64_fit_starts_from_the_near_light_baseline(sphere32):
    """fit.dtype float64 on float32 images: the near-light least-squares start runs in the rig's
    float64 (its loop once mixed the two) and the fit is as exact as the float32 one."""
    with jax.enable_x64(True):
        res = fit_scene(sphere32, _cfg(fit={"dtype": "float64"}), log=None)
    assert res.metrics["model_mean_angular_error_deg"] < 0.05
    assert res.metrics["depth_rel_rmse"] < 1e-3


@pytest.mark.slow
@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("scene", ["sphere", "heightfield"])
def test_the_fit_meets_the_depth_accuracy_target_at_128(scene, dtype):
    """Issue 3's acceptance: noise-free 128², 8 near point lights, Lambert, albedo free, from the
    least-squares start: ≤ 0.05° against the true depth map's normals and depth relative RMSE
    ≤ 1e-4.  Measured (benchmarks/accuracy.py) float32 1.7e-5 and 9.9e-6, float64 1.9e-5 and
    1.1e-5; float32 with the depth held as log z stopped at 2.4e-4 and 3.9e-4."""
    with jax.enable_x64(True):  # the images correctly rounded to float32, as the benchmark's
        sc = make_scene(scene=scene, size=128, num_lights=8, albedo="blobs")
    with jax.enable_x64(dtype == "float64"):  # (a float64 fit turns x64 on for the process)
        res = fit_scene(
            sc,
            config_from_dict({"data": {"size": 128, "scene": scene}, "fit": {"dtype": dtype}, "loss": {"data": "l2"}}),
            log=None,
        )
    assert res.metrics["model_mean_angular_error_deg"] < 0.05
    assert res.metrics["depth_rel_rmse"] < 1e-4


def _depth_problems(camera, dtype):
    """The problem of a 16² sphere with the depth measured from a start z₀ (structured LM) and
    with it held as log z (the generic LM), and raw depths of each for one depth z ≠ z₀."""
    from sfs_jax.fitting.problem import as_dtype
    from sfs_jax.model.camera import OrthographicCamera

    cam = OrthographicCamera(2.6 / 16, 7.5, 7.5) if camera == "orthographic" else None
    with jax.enable_x64(True):
        sc = make_scene(
            scene="sphere",
            size=16,
            num_lights=4,
            albedo="blobs",
            camera=cam,
            light_type="directional" if cam else "point",
            dtype=np.float64,
        )
    out = []
    for solver in ("lm", "lm_generic"):
        cfg = _cfg(data={"size": 16}, fit={"solver": solver, "init": "truth", "dtype": dtype})
        tmpl = truth_start(sc, cfg)
        z0 = np.asarray(sc.truth.depth, np.float64) * (1 + 0.02 * np.cos(np.arange(16) / 3.0))[:, None]
        tmpl = as_dtype(eqx.tree_at(lambda p: p.depth, tmpl, jnp.asarray(z0)), jnp.dtype(dtype))
        out.append(build_problem(sc, cfg, tmpl, ("depth", "albedo")))
    rel, logz = out
    m = np.asarray(sc.mask, bool)
    z = np.where(m, np.asarray(sc.truth.depth, np.float64), 1.0)  # the truth: the start is 2 % off it
    u = np.where(m, np.log(z) - np.log(np.where(m, np.asarray(rel.depth_ref[0], np.float64), 1.0)), 0.0)
    return rel, logz, u, np.log(z), sc


@pytest.mark.parametrize("camera", ["pinhole", "orthographic"])
def test_depth_measured_from_the_start_is_the_log_depth_energy_and_rounds_less(camera):
    """u = log(z/z₀), with z₀'s differences taken in float64 (energy.depth_reference), gives the
    residuals of log z (float64, to rounding); in float32 its residuals near z₀ carry far less
    rounding than log z's, whose per-pixel quantum (1.2e-7) the normals' differences amplify."""
    from sfs_jax.energy import residuals

    with jax.enable_x64(True):
        rel, logz, u, lz, _ = _depth_problems(camera, "float64")
        assert rel.depth_ref is not None and logz.depth_ref is None
        a = {"albedo": rel.init_raw["albedo"]}
        r_rel = residuals({**a, "depth": jnp.asarray(u)}, rel)[0]
        r_log = residuals({**a, "depth": jnp.asarray(lz)}, logz)[0]
        np.testing.assert_allclose(np.asarray(r_rel), np.asarray(r_log), rtol=0, atol=1e-12)
        truth = np.asarray(r_log)
    rel, logz, u, lz, _ = _depth_problems(camera, "float32")
    a = {"albedo": rel.init_raw["albedo"]}
    err = lambda r: float(np.sqrt(np.mean((np.asarray(r, np.float64) - truth) ** 2)))  # noqa: E731
    e_rel = err(residuals({**a, "depth": jnp.asarray(u, jnp.float32)}, rel)[0])
    e_log = err(residuals({**a, "depth": jnp.asarray(lz, jnp.float32)}, logz)[0])
    assert e_rel < 0.25 * e_log, (e_rel, e_log)  # measured 0.16 (pinhole), 0.13 (orthographic)


def test_relative_depth_keeps_the_log_depth_fits_steps_and_result(sphere32, monkeypatch):
    """The step test measures u's steps against log z (StructuredLevenbergMarquardt._step_scale):
    in float64 the fit with u takes the steps the fit with log z takes, to the same depth."""
    import sfs_jax.fitting.problem as P

    cfg = _cfg(fit={"dtype": "float64"})
    with jax.enable_x64(True):
        rel = fit_scene(sphere32, cfg, log=None)
        monkeypatch.setattr(P, "relative_depth", lambda cfg: False)
        logz = fit_scene(sphere32, cfg, log=None)
    assert [s.steps for s in rel.stages] == [s.steps for s in logz.stages]
    np.testing.assert_allclose(rel.depth, logz.depth, rtol=1e-6)


def test_float32_robust_fit_with_x64_enabled_stays_float32(sphere32):
    """A float32 fit in a process with x64 on (a float64 fit turns it on): the loss weights take
    the problem's dtype, where float64 weights had promoted the Geman–McClure residuals and
    optimistix refused the mixed types (a TypeError in every robust float32 fit after one)."""
    with jax.enable_x64(True):
        res = fit_scene(
            sphere32, _cfg(fit={"max_steps": 5}, loss={"data": "geman_mcclure", "lambda_albedo": 0.1}), log=None
        )
    assert res.params.depth.dtype == jnp.float32
    assert res.metrics["model_mean_angular_error_deg"] < 1.0


def test_fit_improves_on_baseline_and_is_deterministic(sphere32):
    base = fit_scene(sphere32, _cfg(fit={"refine": False}), log=None)
    fit1 = fit_scene(sphere32, _cfg(), log=None)
    fit2 = fit_scene(sphere32, _cfg(), log=None)
    assert fit1.metrics["model_mean_angular_error_deg"] < 0.5 * base.metrics["model_mean_angular_error_deg"]
    np.testing.assert_array_equal(fit1.depth, fit2.depth)
    np.testing.assert_array_equal(fit1.albedo, fit2.albedo)


def test_robust_loss_resists_cast_shadows():
    """Grazing lights cast shadows (~8% of observations) the model lacks: L2 is dragged off by
    them (~7.7° measured), Geman–McClure after an L2 warm start is not (~1.1°)."""
    sc = make_scene(
        scene="heightfield",
        size=32,
        num_lights=8,
        albedo="uniform",
        shadows=True,
        noise=0.01,
        seed=1,
        light_polar_deg=70.0,
    )
    assert 1 - sc.truth.visibility[:, sc.mask].mean() > 0.05
    at = {"init_depth": OBJECT_DEPTH}  # the distance the generator placed the object at
    l2 = fit_scene(sc, _cfg(fit=at), log=None).metrics["model_mean_angular_error_deg"]
    gm = fit_scene(sc, _cfg(fit=at, loss={"data": "geman_mcclure", "eta": 0.05}), log=None).metrics[
        "model_mean_angular_error_deg"
    ]
    assert gm < 0.5 * l2 and gm < 2.0


def test_graduated_non_convexity_where_the_l2_warm_start_leaves_outliers():
    """loss.gnc auto: cast shadows leave > 1 % of the L2 fit's residuals above 3η, so the robust
    stage is annealed from 8η and 3η, and ends nearer the surface than at η alone (7.2° against
    3.9° measured); a shadow-free scene gets no extra stages; gnc: on forces them."""
    sc = make_scene(
        scene="heightfield",
        size=32,
        num_lights=8,
        albedo="blobs",
        light_distance=5.0,
        noise=0.01,
        seed=0,
        shadows=True,
        light_polar_deg=60.0,
    )
    gm = lambda g: _cfg(loss={"data": "geman_mcclure", "gnc": g})  # noqa: E731
    off = fit_scene(sc, gm("off"), log=None)
    auto = fit_scene(sc, gm("auto"), log=None)
    assert [s.name for s in off.stages] == ["l2", "robust"]
    assert [s.name for s in auto.stages] == ["l2", "robust_gnc0", "robust_gnc1", "robust"]
    err = lambda r: r.metrics["model_mean_angular_error_deg"]  # noqa: E731
    assert err(auto) < 0.7 * err(off)
    clean = make_scene(
        scene="heightfield", size=32, num_lights=8, albedo="blobs", light_distance=5.0, noise=0.01, seed=0
    )
    assert [s.name for s in fit_scene(clean, gm("auto"), log=None).stages] == ["l2", "robust"]
    assert [s.name for s in fit_scene(clean, gm("on"), log=None).stages] == [
        "l2",
        "robust_gnc0",
        "robust_gnc1",
        "robust",
    ]


def test_geman_mcclure_residual_saturates_without_overflow():
    """x/sqrt(η² + x²) written directly overflows in float32 beyond |x| ≈ 1.8e19 (value 0, NaN
    derivative): a pixel whose albedo ran off had stalled every later LM step."""
    from sfs_jax.losses import geman_mcclure, geman_mcclure_residual

    x = jnp.asarray([-1e38, -3e20, -0.05, 0.0, 0.03, 0.05, 0.2, 3e20, 1e38], jnp.float32)
    r = np.asarray(geman_mcclure_residual(x, 0.05))
    assert np.all(np.isfinite(r)) and r[0] == -1.0 and r[-1] == 1.0
    ref = np.asarray(x, np.float64)[1:-1]
    np.testing.assert_allclose(r[1:-1], ref / np.sqrt(0.05**2 + ref**2), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(geman_mcclure(x, 0.05)), r * r, rtol=1e-6)
    g = np.asarray(jax.vmap(jax.grad(lambda t: geman_mcclure_residual(t, 0.05)))(x))
    assert np.all(np.isfinite(g)) and g[0] == 0.0 and g[3] == pytest.approx(20.0)
    with jax.enable_x64(True):  # both branches and the seam between them at |x| = η
        for x0 in (-1.3, -0.05, -0.0499, 0.0, 0.0501, 0.05, 0.4, 7.0):
            check_grads(
                lambda t: geman_mcclure_residual(t, 0.05),
                (jnp.asarray(x0, jnp.float64),),
                order=2,
                modes=["fwd", "rev"],
                eps=1e-7,
            )


def test_light_intensity_refinement_with_gauge(sphere32):
    # intensities off by up to 20%: light 0 is the gauge anchor, the others are refined
    import dataclasses

    import equinox as eqx

    rng = np.random.default_rng(0)
    scale = jnp.asarray(np.r_[1.0, 1 + 0.2 * rng.uniform(-1, 1, 7)], jnp.float32)
    wrong = eqx.tree_at(lambda l: l.intensity, sphere32.lights, sphere32.lights.intensity * scale)
    sc = dataclasses.replace(sphere32, lights=wrong)
    stages = [
        {"name": "shape", "free": ["depth", "albedo"]},
        {"name": "joint", "free": ["depth", "albedo", "light_intensity"], "rounds": 1},
    ]
    res = fit_scene(sc, _cfg(fit={"stages": stages, "max_steps": 60, "cg_steps": 100}), log=None)
    fitted = np.asarray(res.params.lights.intensity)
    np.testing.assert_allclose(fitted, np.asarray(sphere32.lights.intensity), rtol=2e-2)


def test_light_intensity_refinement_by_alternation(sphere32, monkeypatch):
    """More shared scalars than the structured step takes jointly (MAX_SHARED, here 0): the
    stage alternates shape | intensities for its rounds, then polishes them jointly."""
    import dataclasses

    import equinox as eqx

    from sfs_jax.fitting import stages as S

    monkeypatch.setattr(S, "MAX_SHARED", 0)
    rng = np.random.default_rng(0)
    scale = jnp.asarray(np.r_[1.0, 1 + 0.2 * rng.uniform(-1, 1, 7)], jnp.float32)
    wrong = eqx.tree_at(lambda l: l.intensity, sphere32.lights, sphere32.lights.intensity * scale)
    sc = dataclasses.replace(sphere32, lights=wrong)
    stages = [
        {"name": "shape", "free": ["depth", "albedo"]},
        {"name": "alternate", "free": ["depth", "albedo", "light_intensity"], "rounds": 2},
    ]
    res = fit_scene(sc, _cfg(fit={"stages": stages, "max_steps": 60, "cg_steps": 100}), log=None)
    assert res.stages[1].steps > 0 and np.isfinite(res.stages[1].cost)
    true = np.asarray(sphere32.lights.intensity)
    before = np.max(np.abs(np.asarray(wrong.intensity) / true - 1))
    after = np.max(np.abs(np.asarray(res.params.lights.intensity) / true - 1))
    # the alternation refines the ±20 % error tenfold or so (the joint step reaches < 2 %)
    assert after < 0.15 * before, (before, after)


def test_bad_free_variables(sphere32):
    with pytest.raises(DataError, match="light_radius"):
        fit_scene(sphere32, _cfg(fit={"stages": [{"free": ["depth", "light_radius"]}]}), log=None)
    with pytest.raises(ValueError, match="cannot both be free"):
        fit_scene(sphere32, _cfg(fit={"stages": [{"free": ["albedo", "gain", "light_intensity"]}]}), log=None)


def test_one_traced_residual_is_l2_exactly_and_geman_mcclure_to_rounding():
    """The data term's switch (inv_eta, gain): (0, 1) is the plain residual bitwise, (1/η, 1/η)
    the Geman–McClure residual to float32 rounding, overflow-safe, with finite gradients at
    0, at the branch seam |x| = η and far out."""
    from sfs_jax.losses import geman_mcclure_residual, loss_switch, switched_residual

    x = jnp.asarray([-1e38, -3e20, -0.05, -1e-3, 0.0, 0.03, 0.05, 0.2, 3e20, 1e38], jnp.float32)
    l2 = switched_residual(x, *(jnp.float32(v) for v in loss_switch(None)))
    np.testing.assert_array_equal(np.asarray(l2), np.asarray(x))
    gm = np.asarray(switched_residual(x, *(jnp.float32(v) for v in loss_switch(0.05))))
    np.testing.assert_allclose(gm, np.asarray(geman_mcclure_residual(x, 0.05)), rtol=2e-7, atol=0)
    g = jax.vmap(jax.grad(lambda t: switched_residual(t, jnp.float32(20.0), jnp.float32(20.0))))(x)
    assert np.all(np.isfinite(np.asarray(g)))
    with jax.enable_x64(True):
        for eta in (None, 0.05):
            inv, gain = (jnp.asarray(v, jnp.float64) for v in loss_switch(eta))
            for x0 in (-1.3, -0.05, -0.0499, 0.0, 0.0501, 0.05, 0.4, 7.0):
                check_grads(
                    lambda t: switched_residual(t, inv, gain),
                    (jnp.asarray(x0, jnp.float64),),
                    order=2,
                    modes=["fwd", "rev"],
                    eps=1e-7,
                )


def test_the_l2_and_robust_stages_share_one_compiled_program():
    """The default schedule (L2 warm start, then Geman–McClure) and the working-distance trials
    solve with one program: the loss is a traced switch, not a static choice."""
    from sfs_jax.solvers import backends

    backends.clear_compiled()
    scene = make_scene(size=16)
    cfg = config_from_dict({"data": {"size": 16}, "loss": {"data": "geman_mcclure"}, "fit": {"max_steps": 20}})
    res = fit_scene(scene, cfg, log=None)
    assert [s.name for s in res.stages] == ["l2", "robust"]
    assert len(res.init["working_distance"]["trials"]) == len(DISTANCE_TRIALS)
    assert backends.num_compiled() == 1


@pytest.mark.parametrize("solver", ["lm", "lm_generic"], ids=["depth-from-start", "log-depth"])
@pytest.mark.parametrize("robust", [False, True])
def test_energy_gradients(robust, solver):
    """check_grads of the whole energy (data term, albedo prior, robust residuals), with the
    depth measured from the start (the structured LM's) and held as log z (the others')."""
    with jax.enable_x64(True):
        sc = make_scene(scene="heightfield", size=8, num_lights=4, albedo="blobs", dtype=np.float64)
        cfg = _cfg(data={"size": 8}, fit={"dtype": "float64", "init": "truth", "solver": solver})
        tmpl = truth_start(sc, cfg)
        tmpl = jax.tree.map(lambda x: x.astype(jnp.float64) if eqx_inexact(x) else x, tmpl)
        names = ("depth", "albedo", "light_position")
        prob = build_problem(sc, cfg, tmpl, names)
        assert (prob.depth_ref is not None) == (solver == "lm")
        lw = LossWeights(eta=0.05 if robust else None, lambda_albedo=0.1, eta_albedo=0.1 if robust else None)
        import equinox as eqx

        prob = eqx.tree_at(lambda p: p.loss, prob, lw)
        free = {n: prob.init_raw[n] for n in names}
        rng = np.random.default_rng(0)
        free = {k: v + 1e-3 * jnp.asarray(rng.standard_normal(v.shape)) for k, v in free.items()}

        @jax.jit  # one compiled program, not thousands of op-by-op dispatches
        def e(free):
            return sum(jnp.sum(r * r) for r in residuals(free, prob))

        assert np.isfinite(float(e(free)))
        check_grads(e, (free,), order=2, modes=["fwd", "rev"], eps=1e-6, atol=1e-4, rtol=1e-4)


def test_grey_albedo_of_colour_images_gradients_and_fit():
    """model.albedo_colour: grey — one albedo (H, W) predicting every channel of colour images:
    check_grads of its energy; on a grey object seen in colour it fits as well as an albedo per
    channel with a third of the albedo values, on a coloured object it cannot."""
    import dataclasses

    import equinox as eqx

    with jax.enable_x64(True):
        sc = make_scene(scene="heightfield", size=8, num_lights=4, albedo="blobs", channels=3, dtype=np.float64)
        cfg = _cfg(data={"size": 8}, model={"albedo_colour": "grey"}, fit={"dtype": "float64", "init": "truth"})
        tmpl = truth_start(sc, cfg)
        tmpl = jax.tree.map(lambda x: x.astype(jnp.float64) if eqx_inexact(x) else x, tmpl)
        assert tmpl.material.albedo.shape == (8, 8)
        prob = build_problem(sc, cfg, tmpl, ("depth", "albedo"))
        prob = eqx.tree_at(lambda p: p.loss, prob, LossWeights(eta=0.05, lambda_albedo=0.1, eta_albedo=0.1))
        assert residuals({}, prob)[0].shape == sc.images.shape
        free = {n: prob.init_raw[n] + 1e-3 for n in ("depth", "albedo")}
        check_grads(
            jax.jit(lambda f: sum(jnp.sum(r * r) for r in residuals(f, prob))),
            (free,),
            order=2,
            modes=["fwd", "rev"],
            eps=1e-6,
            atol=1e-4,
            rtol=1e-4,
        )
    grey_obj = make_scene(scene="sphere", size=32, num_lights=8, albedo="blobs", noise=0.002)
    grey_obj = dataclasses.replace(grey_obj, images=np.repeat(grey_obj.images[..., None], 3, -1))
    colour_obj = make_scene(scene="sphere", size=32, num_lights=8, albedo="blobs", noise=0.002, channels=3)
    fits = {
        (name, col): fit_scene(sc, _cfg(model={"albedo_colour": col}), log=None)
        for name, sc in (("grey", grey_obj), ("colour", colour_obj))
        for col in ("grey", "rgb")
    }
    g = fits["grey", "grey"]
    assert g.albedo.shape == (32, 32) and g.model["albedo_colour"] == "grey"
    assert g.images.shape == grey_obj.images.shape  # the prediction in every channel
    assert fits["grey", "rgb"].model["albedo_colour"] == "rgb"
    err = lambda r: r.metrics["model_mean_angular_error_deg"]  # noqa: E731
    assert err(g) < 0.5 and err(g) <= err(fits["grey", "rgb"]) + 0.01  # 0.2 % noise: ~0.16° either way
    assert g.stages[-1].cost == pytest.approx(fits["grey", "rgb"].stages[-1].cost, rel=0.05)
    assert fits["colour", "grey"].stages[-1].cost > 10 * fits["colour", "rgb"].stages[-1].cost


def test_uniform_albedo_energy_gradients_and_fit():
    """model.albedo: uniform — one raw value broadcast over the object, check_grads of the energy
    with it and an ambient offset free; a fit of uniform-albedo data recovers the value."""
    import equinox as eqx

    with jax.enable_x64(True):
        sc = make_scene(scene="heightfield", size=8, num_lights=4, albedo="uniform", ambient=0.03, dtype=np.float64)
        cfg = _cfg(data={"size": 8}, model={"albedo": "uniform"}, fit={"dtype": "float64", "init": "truth"})
        tmpl = truth_start(sc, cfg)
        tmpl = jax.tree.map(lambda x: x.astype(jnp.float64) if eqx_inexact(x) else x, tmpl)
        names = ("depth", "albedo", "ambient")
        prob = build_problem(sc, cfg, tmpl, names)
        assert prob.init_raw["albedo"].shape == () and not prob.albedo_per_pixel
        prob = eqx.tree_at(lambda p: p.loss, prob, LossWeights(eta=0.05, lambda_albedo=0.1, eta_albedo=0.1))
        free = {n: prob.init_raw[n] + 1e-3 for n in names}
        e = jax.jit(lambda f: sum(jnp.sum(r * r) for r in residuals(f, prob)))
        assert np.isfinite(float(e(free)))
        check_grads(e, (free,), order=2, modes=["fwd", "rev"], eps=1e-6, atol=1e-4, rtol=1e-4)
    sc = make_scene(scene="sphere", size=32, num_lights=8, albedo="uniform", ambient=0.05)
    stages = [{"name": "l2", "free": ["depth", "albedo", "ambient"], "loss": "l2"}]
    res = fit_scene(sc, _cfg(model={"albedo": "uniform"}, fit={"stages": stages}), log=None)
    a = res.albedo[sc.mask]
    assert np.ptp(a) == 0.0  # one value over the object
    assert abs(float(res.params.material.ambient) - 0.05) < 1e-3
    assert res.metrics["albedo_rel_error"] < 1e-3 and res.metrics["model_mean_angular_error_deg"] < 0.05
    assert res.model["albedo"] == "uniform"


def eqx_inexact(x):
    return hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.inexact)


# --------------------------------------------------------------------------- coarse to fine


def test_upsample_field_inverts_block_averaging_of_linear_fields():
    from sfs_jax.fitting.pyramid import upsample_field
    from sfs_jax.preprocess import block_mean

    v, u = np.mgrid[0:16, 0:20].astype(np.float64)
    fine = 3.0 + 0.25 * u - 0.5 * v
    coarse = block_mean(fine, 2)
    mask = np.ones(coarse.shape, bool)
    up = upsample_field(coarse, mask, fine.shape)
    # exact inside (bilinear interpolation of a linear field); the outer pixel ring extrapolates
    np.testing.assert_allclose(up[1:-1, 1:-1], fine[1:-1, 1:-1], atol=1e-12)
    # outside-mask values are never read: poisoning them changes nothing inside
    mask[:, :3] = False
    poisoned = np.where(mask, coarse, 1e6)
    up2 = upsample_field(poisoned, mask, fine.shape)
    assert np.abs(up2).max() < 100


def _border_normal_error(scene, depth):
    """Mean angle (°) between the normals of ``depth`` and of the true depth on the mask's
    border pixels (those with a 4-neighbour outside the mask)."""
    from scipy import ndimage

    from sfs_jax.model.geometry import normals_from_depth

    m = np.asarray(scene.mask, bool)
    border = m & ~ndimage.binary_erosion(m)
    n = lambda z: np.asarray(normals_from_depth(scene.camera, jnp.asarray(z, jnp.float32), jnp.asarray(m)))  # noqa: E731
    cos = np.clip(np.sum(n(depth) * n(scene.truth.depth), -1), -1, 1)
    return float(np.degrees(np.arccos(cos[border])).mean())


def test_prolonged_depth_keeps_its_slope_at_the_silhouette():
    """Fine pixels beyond the coarse silhouette take the coarse depth's linear extrapolation:
    the nearest-value fill made them flat and their normals tens of degrees off (then a
    Blinn–Phong coarse-to-fine fit ran its border albedos away)."""
    from sfs_jax.fitting.pyramid import pyramid, upsample_field

    scene = make_scene(scene="sphere", size=64, num_lights=8)
    coarse, fine = pyramid(scene, 1)
    up = lambda **kw: upsample_field(coarse.truth.depth, coarse.mask, fine.shape, **kw)  # noqa: E731
    flat, kept = _border_normal_error(fine, up()), _border_normal_error(fine, up(extrapolate=True))
    assert kept < 0.5 * flat, (kept, flat)
    # inside, where no coarse pixel outside the mask is read, nothing changes
    from scipy import ndimage

    inner = np.kron(ndimage.binary_erosion(np.asarray(coarse.mask, bool), iterations=2), np.ones((2, 2), bool))
    np.testing.assert_allclose(up(extrapolate=True)[inner], up()[inner], rtol=1e-12)


def test_pyramid_halves_and_stops_before_the_mask_vanishes(sphere32):
    from sfs_jax.fitting.pyramid import pyramid

    levels = pyramid(sphere32, 6)
    shapes = [s.shape for s in levels]
    assert shapes[-1] == sphere32.shape
    assert all(a[0] * 2 == b[0] for a, b in zip(shapes, shapes[1:]))
    assert 1 < len(levels) < 7 and all(s.mask.sum() >= 16 for s in levels)


def test_coarse_to_fine_fit_reaches_the_plain_fits_accuracy(sphere32):
    at = {"init_depth": OBJECT_DEPTH}  # the distance the generator placed the object at
    plain = fit_scene(sphere32, _cfg(fit=at), log=None)
    c2f = fit_scene(sphere32, _cfg(fit={**at, "coarse_to_fine": 1}), log=None)
    assert [r.name for r in c2f.stages] == ["l2@1/2", "l2"]
    assert c2f.init["levels"] == [[s // 2 for s in c2f.init["levels"][1]], c2f.init["levels"][1]]
    assert c2f.metrics["model_mean_angular_error_deg"] < max(2.0 * plain.metrics["model_mean_angular_error_deg"], 0.05)
    assert c2f.metrics["depth_rel_rmse"] < 1e-3


# --------------------------------------------------------------------------- Blinn–Phong (issue 3)


@pytest.fixture(scope="module")
def highlights32():
    return make_scene(
        scene="sphere", size=32, num_lights=8, albedo="blobs", reflectance="blinn_phong", specular=0.5, shininess=30.0
    )


def test_blinn_phong_coarse_to_fine_fit_reaches_the_plain_fits_accuracy(highlights32):
    bp = {"reflectance": "blinn_phong"}
    plain = fit_scene(highlights32, _cfg(model=bp), log=None)
    c2f = fit_scene(highlights32, _cfg(model=bp, fit={"coarse_to_fine": 1}), log=None)
    assert c2f.metrics["model_mean_angular_error_deg"] < max(
        2.0 * plain.metrics["model_mean_angular_error_deg"], 0.1
    ), (c2f.metrics, plain.metrics)


def test_specular_start_estimates_the_lobe(highlights32):
    """The least-squares start of a Blinn–Phong model leaves out each pixel's brightest
    observations, estimates (s, α) by variable projection and takes the lobe off the images
    before solving again: it starts near s = 0.5, α = 30 instead of the config's 0.1, 20."""
    cfg = _cfg(model={"reflectance": "blinn_phong"})
    from sfs_jax.fitting.light_model import model_lights

    params, info = initial_params(highlights32.inputs(), cfg, model_lights(highlights32.lights, "point"))
    assert abs(float(np.mean(params.material.specular)) - 0.5) < 0.025
    assert abs(float(params.material.shininess) - 30.0) < 1.5
    # a value the config sets is kept
    cfg = _cfg(model={"reflectance": "blinn_phong", "specular_init": 0.1, "shininess_init": 20.0})
    params, _ = initial_params(highlights32.inputs(), cfg, model_lights(highlights32.lights, "point"))
    assert float(np.mean(params.material.specular)) == pytest.approx(0.1)
    assert float(params.material.shininess) == pytest.approx(20.0)


def test_a_start_with_non_finite_residuals_is_an_error_not_a_result(sphere32):
    """A stage that starts at NaN residuals rejects every step and returns its start: the fit
    says so (FitError naming the stage and what to check) instead of writing NaN outputs."""
    from sfs_jax.fitting.stages import FitError

    good = fit_scene(sphere32, _cfg(fit={"max_steps": 2}), log=None)
    depth = np.asarray(good.params.depth).copy()
    i, j = np.argwhere(sphere32.mask)[len(np.argwhere(sphere32.mask)) // 2]
    depth[i, j] = np.nan
    bad = eqx.tree_at(lambda p: p.depth, good.params, jnp.asarray(depth))
    with pytest.raises(FitError, match=r"stage 'l2'.*non-finite residuals.*fit.init: plane"):
        fit_scene(sphere32, _cfg(fit={"max_steps": 2}), log=None, init_params=bad)


def test_specular_start_keeps_a_round_only_while_it_explains_the_images_better():
    """A broad lobe (s = 0.3, α = 5) is nearly a Lambert term: its estimate at the least-squares
    shape overshoots (s 0.57, α 2.9), the compensated solve bends the shape, and further rounds
    diverged (depths 1e-13 to 3e19; the fit's residuals NaN from its first step).  A round that
    explains the images worse than the last is undone: the start stays near the object, and the
    fit from it reaches the discretisation error (0.54° here, 80.7° and NaN before)."""
    sc = make_scene(
        scene="sphere", size=64, num_lights=8, albedo="blobs", reflectance="blinn_phong", specular=0.3, shininess=5.0
    )
    from sfs_jax.fitting.light_model import model_lights
    from sfs_jax.fitting.pyramid import crop_to_mask

    cfg = config_from_dict({"data": {"size": 64}, "model": {"reflectance": "blinn_phong"}, "loss": {"data": "l2"}})
    cropped, _ = crop_to_mask(sc)
    params, info = initial_params(cropped.inputs(), cfg, model_lights(cropped.lights, "point"))
    z = np.asarray(params.depth)[np.asarray(cropped.mask, bool)]
    true = np.asarray(cropped.truth.depth)[np.asarray(cropped.mask, bool)]
    assert np.all(np.isfinite(z))
    assert np.max(np.abs(z / true - 1.0)) < 0.2, (z.min(), z.max())  # the start: within 5 % here
    res = fit_scene(sc, cfg, log=None)
    assert np.isfinite(res.metrics["model_mean_angular_error_deg"])
    assert res.metrics["mean_angular_error_deg"] < 1.0
    assert res.metrics["depth_rel_rmse"] < 1e-3


@pytest.mark.slow
def test_blinn_phong_highlights_are_fitted(highlights32):
    """Issue 3: noise-free Blinn–Phong highlights (s = 0.5, α = 30) under point lights are fitted
    to ≤ 0.2° of the true depth map's normals (from the config's s = 0.1, α = 20 start the
    fit ended at 4.9°, the depth scale drifting by 15%)."""
    res = fit_scene(highlights32, _cfg(model={"reflectance": "blinn_phong"}, fit={"max_steps": 40}), log=None)
    m = res.metrics
    assert m["model_mean_angular_error_deg"] < 0.2
    assert m["depth_rel_rmse"] < 0.01
    assert float(res.params.material.specular) == pytest.approx(0.5, rel=0.02)
    assert float(res.params.material.shininess) == pytest.approx(30.0, rel=0.02)
