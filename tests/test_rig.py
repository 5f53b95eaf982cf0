"""The rig analysis (sfs_jax.apps.rig, ``sfs-jax rig``): the physics of point vs area irradiance, the
effective point light, the fit error's growth with R/d, and the command's outputs and errors."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from sfs_jax import lights as L
from sfs_jax.apps import rig as R
from sfs_jax.apps.cli import main
from sfs_jax.config import ConfigError

# one tiny rig shape for every fit in this file (the fit compiles once per shape)
SIZE, K = 24, 4


def _ring(kind="sphere", radius=0.1, distance=5.0, **analysis):
    return {
        "ring": {"type": kind, "num_lights": K, "distance": distance, "polar_deg": 40.0, "radius": radius},
        "object": {"distance": 5.0, "radius": 1.0},
        "camera": {"size": SIZE},
        "analysis": {"max_steps": 30, **analysis},
    }


def _on_axis(light_kind, r_over_d, d=1.0, intensity=2.0):
    """A light at the origin facing +z and the point (0, 0, d) on its axis."""
    rad = r_over_d * d
    if light_kind == "sphere":
        light = L.SphereLight(jnp.zeros(3), rad, intensity)
    else:
        light = L.DiscLight(jnp.zeros(3), jnp.array([0.0, 0.0, 1.0]), rad, intensity, rings=12, segments=24)
    return light, R.naive_point_light(light), jnp.array([[0.0, 0.0, d]])


# --------------------------------------------------------------------------- physics


@pytest.mark.parametrize("r_over_d", [0.05, 0.2, 0.5])
def test_sphere_light_is_exactly_its_point_light_above_the_horizon(r_over_d):
    """Snyder/Nusselt: while the whole sphere is above the horizon (ω ≤ 90° - σ) a sphere light
    gives E = I cos ω / d², exactly the point light; it deviates only in the horizon band, is
    (σ - sin σ cos σ)/(π sin²σ) of the facing irradiance at ω = 90°, and 0 beyond 90° + σ."""
    d, inten = 1.5, 2.0
    light, point, X = _on_axis("sphere", r_over_d, d, inten)
    sigma = np.arcsin(r_over_d)
    om = np.linspace(0.0, np.pi, 721)
    e_a, e_p, e_f = (
        np.asarray(v, np.float64) for v in R.deviation_samples(light, point, X, jnp.asarray(om), jnp.zeros(1))
    )
    e_a, e_p = e_a[0, 0], e_p[0, 0]
    closed = inten * np.maximum(np.cos(om), 0.0) / d**2
    np.testing.assert_allclose(e_p, closed, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(float(e_f[0]), inten / d**2, rtol=1e-6)
    above = om <= np.pi / 2 - sigma - 1e-3
    np.testing.assert_allclose(e_a[above], closed[above], rtol=2e-6, atol=1e-7)
    dev = np.asarray(R.relative_deviation(e_a, e_p, e_f[0]))
    assert np.abs(dev[above]).max() < 1e-5
    band = (om > np.pi / 2 - sigma + 1e-3) & (om < np.pi / 2 + sigma - 1e-3)
    assert band.sum() > 3 and (e_a[band] > e_p[band]).all() and dev[band].min() > 0
    assert (e_a[om > np.pi / 2 + sigma + 1e-3] == 0).all()
    h = np.argmin(np.abs(om - np.pi / 2))
    np.testing.assert_allclose(e_a[h] / e_f[0], R.sphere_horizon_irradiance(sigma), rtol=1e-4)


@pytest.mark.parametrize("r_over_d", [0.1, 0.5, 1.0])
def test_disc_seen_on_its_axis_is_a_uniform_cap(r_over_d):
    """A Lambertian disc (radiance I/(πR²)) seen from its axis fills a cone of half-angle
    α = atan(R/d) with uniform radiance, so E(ω) = I/(R² + d²) · I_sub(ω, α)/sin²α (Snyder's
    cap): the disc's quadrature and the sphere light's closed form must agree for every normal.
    Its deviation from the point light is then -(R/d)²/(1 + (R/d)²) while the cap is above the
    horizon (E_disc = I cos ω/(R² + d²))."""
    d, inten = 1.3, 2.0
    light = L.DiscLight(jnp.zeros(3), jnp.array([0.0, 0.0, 1.0]), r_over_d * d, inten, rings=16, segments=64)
    point = R.naive_point_light(light)
    om = np.linspace(0.0, np.pi, 361)
    e_a, e_p, e_f = R.deviation_samples(light, point, jnp.array([[0.0, 0.0, d]]), jnp.asarray(om), jnp.zeros(1))
    e_a, e_p, e_f = np.asarray(e_a)[0, 0], np.asarray(e_p)[0, 0], float(e_f[0])
    sin_a = r_over_d / np.sqrt(1 + r_over_d**2)
    facing = inten / (d * d * (1 + r_over_d**2))
    cap = facing * np.asarray(L.sphere_cap_irradiance(jnp.cos(jnp.asarray(om)), sin_a))
    np.testing.assert_allclose(e_a, cap, rtol=0, atol=3e-4 * facing)
    above = om <= np.pi / 2 - np.arcsin(sin_a) - 1e-3
    np.testing.assert_allclose(e_a[above], facing * np.cos(om[above]), rtol=1e-5, atol=1e-6 * facing)
    dev = np.asarray(R.relative_deviation(e_a, e_p, e_f))
    np.testing.assert_allclose(dev[above], R.disc_axis_deviation(r_over_d), rtol=1e-4, atol=1e-6)


def test_deviation_vanishes_as_the_light_shrinks_and_a_disc_matches_its_axis_formula():
    """Worst deviation over the horizon band → 0 as R/d → 0 (linearly for a sphere: 2σ/3π at
    ω = 90°); a disc on its axis deviates by -(R/d)²/(1 + (R/d)²) (E = I/(R² + d²))."""
    vol = R.working_volume([0.0, 0.0, 2.0], 0.2)
    worst = {"sphere": [], "disc": []}
    for q in (0.2, 0.05, 0.0125):
        for kind in worst:
            light, point, X = _on_axis(kind, q)
            worst[kind].append(R.deviation_summary(light, point, vol)["worst_of_facing"])
            if kind == "disc":
                # in float64: in float32 the 128-sample quadrature's rounding alone is ~1e-7 of E,
                # as large as the deviation's tolerance at q = 0.0125 (-1.6e-4)
                with jax.enable_x64(True):
                    light, point, X = _on_axis(kind, q)
                    e_a, e_p, e_f = R.deviation_samples(
                        light, point, X, jnp.zeros(1, jnp.float64), jnp.zeros(1, jnp.float64)
                    )
                    dev = float(R.relative_deviation(e_a, e_p, e_f[:, None, None])[0, 0, 0])
                np.testing.assert_allclose(dev, R.disc_axis_deviation(q), rtol=1e-4, atol=1e-7)
    for kind, w in worst.items():
        assert w[0] > w[1] > w[2] > 0, (kind, w)
        assert w[2] < 0.1 * w[0], (kind, w)
    # the sphere's worst deviation is its horizon value, ~2σ/(3π) (σ = asin R/d at the nearest point)
    q_near = 0.0125 / (2.0 - 0.2)
    np.testing.assert_allclose(worst["sphere"][2], R.sphere_horizon_irradiance(np.arcsin(q_near)), rtol=0.05)


def test_effective_point_light_beats_the_naive_one_on_fresh_samples():
    """The fitted point light mimics a near disc better than its naive point light, also on
    positions and normals it was not fitted on; for a sphere light it is no worse on its own
    objective and stays close to exact elsewhere."""
    rng = np.random.default_rng(3)
    centre = np.array([0.0, 0.0, 5.0])
    vol = R.working_volume(centre, 1.0)
    fresh = centre + rng.uniform(-0.55, 0.55, (40, 3))
    for kind, radius in (("disc", 1.25), ("sphere", 1.25)):
        area = R.rig_lights(R.rig_from_dict(_ring(kind, radius)))[0]
        naive = R.naive_point_light(area)
        eff, info = R.effective_point_light(area, vol)
        l = np.asarray(area.position) - fresh
        l /= np.linalg.norm(l, axis=-1, keepdims=True)
        n = np.asarray(
            R.normals_at_angle(
                jnp.asarray(l),
                jnp.asarray(rng.uniform(0, np.radians(80), 40)),
                jnp.asarray(rng.uniform(0, 2 * np.pi, 40)),
            )
        )
        e_a = np.asarray(area.irradiance(jnp.asarray(fresh), jnp.asarray(n)))
        e_f = np.asarray(area.irradiance(jnp.asarray(fresh), jnp.asarray(l)))
        err = {
            name: np.sqrt(np.mean(((np.asarray(p.irradiance(jnp.asarray(fresh), jnp.asarray(n))) - e_a) / e_f) ** 2))
            for name, p in (("naive", naive), ("effective", eff))
        }
        if kind == "disc":
            assert info["effective_rms"] < 0.7 * info["naive_rms"], info
            assert err["effective"] < 0.7 * err["naive"], err
            # it moves back along the axis (away from the object): a near disc is dimmer than its point
            back = float(np.dot(np.asarray(eff.position) - np.asarray(area.position), np.asarray(area.axis)))
            assert back < 0, back
        else:
            assert info["effective_rms"] <= info["naive_rms"] * (1 + 1e-6), info
            # the naive light is exact above the horizon; the fit trades a little of that for the
            # band around it, where no point light can follow (E_point = 0 beyond 90°)
            assert err["effective"] < 0.005, err


# --------------------------------------------------------------------------- fit error


def test_point_model_fit_error_grows_with_r_over_d():
    """Area-lit synthetic sphere fitted with point lights: small R/d costs little, large costs
    degrees; the true area model fits the large-R scene far better than the point model."""
    errs = {}
    for radius in (0.1, 2.0):  # R/d = 0.02 and 0.4
        rig = R.rig_from_dict(_ring("sphere", radius))
        lights = R.rig_lights(rig)
        errs[radius] = R.point_fit_error(rig, lights)["mean_deg"]
    assert errs[0.1] < 0.5 and errs[2.0] > 1.0 and errs[2.0] > 4 * errs[0.1], errs


# --------------------------------------------------------------------------- the command


def _write(tmp_path, raw, name="rig.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(raw))
    return str(p)


def test_rig_command_writes_outputs_and_refuses_an_existing_folder(tmp_path, capsys):
    cfg = _write(tmp_path, _ring("disc", 0.1, area_fit=False))
    out = tmp_path / "rig_out"
    assert main(["rig", cfg, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    for f in ("rig_report.json", "deviation.png", "effective_lights.json"):
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    rep = json.loads((out / "rig_report.json").read_text())
    assert rep["verdict"] in text and rep["verdict"].count(". ") == 0 and rep["verdict"].endswith(".")
    assert rep["point_ok"] == (rep["fit"]["point"]["mean_deg"] < 0.5)
    assert rep["verdict"].startswith("A point light is accurate enough" if rep["point_ok"] else "A point light is not")
    assert len(rep["lights"]) == K and {"point", "effective_point"} <= set(rep["fit"])
    eff = json.loads((out / "effective_lights.json").read_text())
    assert len(eff["lights"]) == K
    assert {"position", "intensity", "attenuation", "axis", "falloff", "mismatch"} <= set(eff["lights"][0])
    before = (out / "rig_report.json").stat().st_mtime_ns
    assert main(["rig", cfg, "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    assert (out / "rig_report.json").stat().st_mtime_ns == before


@pytest.mark.parametrize(
    "edit, needle",
    [
        (lambda r: r["object"].update(extnt=1.0), "unknown key 'object.extnt'"),
        (lambda r: r["ring"].update(radius=-0.5), "radius > 0"),
        (lambda r: r["ring"].update(distance=0.0), "ring.distance"),
        (lambda r: r["object"].update(distance=-5.0), "object.distance"),
        (lambda r: r["ring"].update(distance=1.05), "overlaps the object"),
        (lambda r: r.update(lights=[{"type": "disc", "position": [3, 0, 2], "radius": 0.1}]), "exactly one of"),
        (lambda r: r["ring"].update(type="disc", falloff=2.0), "Lambertian"),
    ],
)
def test_rig_command_rejects_bad_configs_in_one_line_and_writes_nothing(tmp_path, capsys, edit, needle):
    raw = _ring("sphere", 0.1)
    edit(raw)
    out = tmp_path / "o"
    assert main(["rig", _write(tmp_path, raw), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1, err
    assert not out.exists() and not list(tmp_path.glob(".o*"))


def test_rig_light_list_checks():
    base = {"object": {"distance": 5.0, "radius": 1.0}}
    with pytest.raises(ConfigError, match="Lambertian"):
        R.rig_from_dict({**base, "lights": [{"type": "disc", "position": [3, 0, 2], "radius": 0.1, "falloff": 2.0}]})
    with pytest.raises(ConfigError, match="lights.0.position"):
        R.rig_from_dict({**base, "lights": [{"type": "sphere", "position": [3, 0], "radius": 0.1}]})
    with pytest.raises(ConfigError, match="overlaps"):
        R.rig_from_dict({**base, "lights": [{"type": "sphere", "position": [0, 0, 3.5], "radius": 0.6}]})
    rig = R.rig_from_dict(
        {
            **base,
            "lights": [
                {"type": "point", "position": [3, 0, 2]},
                {"type": "sphere", "position": [-3, 0, 2], "radius": 0.2, "intensity": 7.0},
            ],
        }
    )
    ls = R.rig_lights(rig)
    assert isinstance(ls[0], L.PointLight) and isinstance(ls[1], L.SphereLight)
    np.testing.assert_allclose(float(ls[0].intensity), 3**2 + 3**2)  # default: squared distance to the centre
    assert float(ls[1].intensity) == 7.0
    np.testing.assert_allclose(np.asarray(ls[1].falloff.axis), np.array([3.0, 0.0, 3.0]) / np.sqrt(18), rtol=1e-6)
