"""Output folder: arrays, lights, PNGs, mesh, config and report of a real (tiny) fit; atomic writes."""

from __future__ import annotations

import json

import imageio.v3 as iio
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from sfs_jax import lights as L
from sfs_jax import outputs
from sfs_jax.config import config_from_dict
from sfs_jax.fitting import fit_scene
from sfs_jax.fitting.stages import StageReport, termination
from sfs_jax.model.camera import backproject
from sfs_jax.synthetic import make_scene

ARRAYS = ("depth.npy", "normals.npy", "albedo.npy", "specular.npy")
PNGS = ("normals.png", "albedo.png", "depth.png", "residuals.png", "angular_error.png")
FILES = ARRAYS + PNGS + ("lights.json", "mesh.ply", "config.yaml", "report.json")


@pytest.fixture(scope="module")
def fitted():
    scene = make_scene(size=24, num_lights=6)
    cfg = config_from_dict({"data": {"size": 24, "num_lights": 6}, "fit": {"max_steps": 5}})
    return scene, cfg, fit_scene(scene, cfg, log=None)


@pytest.fixture(scope="module")
def out(fitted, tmp_path_factory):
    scene, cfg, result = fitted
    d = tmp_path_factory.mktemp("outputs") / "run"
    assert outputs.write_outputs(result, scene, cfg, d, extra_report={"load_s": 0.25, "command": "fit"}) == d
    return d


def _leftovers(parent, name):
    return [p.name for p in parent.iterdir() if p.name.startswith(f".{name}.")]


def read_ply(path):
    """A minimal binary-little-endian PLY reader: {element: structured array}, comments."""
    types = {"float": "<f4", "double": "<f8", "uchar": "u1", "int": "<i4", "uint": "<u4"}
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    lines = data[:end].decode("ascii").splitlines()
    assert lines[0] == "ply" and lines[1] == "format binary_little_endian 1.0"
    elements, comments = [], []
    for line in lines[2:-1]:
        kw, *rest = line.split()
        if kw == "comment":
            comments.append(line[len("comment ") :])
        elif kw == "element":
            elements.append((rest[0], int(rest[1]), []))
        elif kw == "property":
            if rest[0] == "list":  # list <count type> <item type> name: fixed at 3 here (triangles)
                elements[-1][2].extend([("n", types[rest[1]]), (rest[3], types[rest[2]], (3,))])
            else:
                elements[-1][2].append((rest[1], types[rest[0]]))
    out, offset = {}, end
    for name, count, fields in elements:
        dt = np.dtype(fields)
        out[name] = np.frombuffer(data, dt, count, offset)
        offset += dt.itemsize * count
    assert offset == len(data), "trailing bytes after the last element"
    return out, comments


def test_every_file_exists_and_loads(out, fitted):
    scene, _, result = fitted
    h, w = scene.shape
    for name in FILES:
        assert (out / name).is_file(), name
    assert not _leftovers(out.parent, out.name)
    shapes = {"depth.npy": (h, w), "normals.npy": (h, w, 3), "albedo.npy": result.albedo.shape, "specular.npy": (h, w)}
    for name, shape in shapes.items():
        a = np.load(out / name)
        assert a.dtype == np.float32 and a.shape == shape, name
    assert iio.imread(out / "normals.png").shape == (h, w, 3)
    assert iio.imread(out / "albedo.png").shape[:2] == (h, w)
    assert iio.imread(out / "depth.png").shape == (h, w, 4)
    for name in ("residuals.png", "angular_error.png"):  # figures: bigger than the map (colorbar, title)
        im = iio.imread(out / name)
        assert im.ndim == 3 and im.shape[1] > w and im.shape[0] > h
    json.loads((out / "lights.json").read_text())
    yaml.safe_load((out / "config.yaml").read_text())


def test_arrays_nan_exactly_outside_mask(out, fitted):
    scene, _, result = fitted
    m = scene.mask
    for name in ARRAYS:
        a = np.load(out / name)
        bad = np.isnan(a) if a.ndim == 2 else np.isnan(a).any(-1)
        np.testing.assert_array_equal(bad, ~m, err_msg=name)
        assert np.isfinite(a[m]).all(), name
    np.testing.assert_array_equal(np.load(out / "depth.npy")[m], result.depth[m])
    assert np.all(np.load(out / "specular.npy")[m] == 0.0)  # Lambert fit


def test_normals_unit_and_facing_the_camera(out, fitted):
    scene, _, _ = fitted
    m = scene.mask
    n = np.load(out / "normals.npy")[m].astype(np.float64)
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-5)
    assert np.all(n[:, 2] < 0)
    X = np.asarray(backproject(scene.camera, jnp.asarray(np.load(out / "depth.npy"))))[m]
    assert np.all(np.sum(n * X, -1) < 0)


def test_normals_png_colouring(out, fitted):
    """Viewer frame: right of the sphere red, top green, centre blue-ish; background black."""
    scene, _, _ = fitted
    m = scene.mask
    rgb = iio.imread(out / "normals.png").astype(int)
    v, u = np.nonzero(m)
    right = (v[np.argmax(u)], u.max())
    top = (v.min(), u[np.argmin(v)])
    centre = (int(round(v.mean())), int(round(u.mean())))
    assert rgb[right][0] > 200 and rgb[top][1] > 200
    assert rgb[centre][2] > 230 and abs(rgb[centre][0] - 128) < 30 and abs(rgb[centre][1] - 128) < 30
    assert np.all(rgb[~m] == 0)
    assert np.all(iio.imread(out / "depth.png")[~m][:, 3] == 0)  # NaN depth transparent
    assert np.all(iio.imread(out / "depth.png")[m][:, 3] == 255)


def test_mesh_ply(out, fitted):
    scene, _, result = fitted
    m = scene.mask
    ply, comments = read_ply(out / "mesh.ply")
    vert, face = ply["vertex"], ply["face"]
    assert comments and any("camera frame" in c for c in comments)
    assert len(vert) == int(m.sum())
    blocks = int(np.sum(m[:-1, :-1] & m[:-1, 1:] & m[1:, :-1] & m[1:, 1:]))
    assert len(face) == 2 * blocks > 0
    assert np.all(face["n"] == 3)
    idx = face["vertex_indices"]
    assert idx.min() >= 0 and idx.max() < len(vert)
    xyz = np.stack([vert["x"], vert["y"], vert["z"]], -1).astype(np.float64)
    expect = np.asarray(backproject(scene.camera, jnp.asarray(result.depth)))[m]
    np.testing.assert_allclose(xyz, expect, rtol=1e-6)
    p0, p1, p2 = xyz[idx[:, 0]], xyz[idx[:, 1]], xyz[idx[:, 2]]
    face_n = np.cross(p1 - p0, p2 - p0)
    assert np.all(np.sum(face_n * (p0 + p1 + p2), -1) < 0)  # wound towards the camera
    assert vert.dtype["red"] == np.uint8 and vert["red"].max() > 0


def test_lights_json_matches_fitted_lights(out, fitted):
    _, _, result = fitted
    data = json.loads((out / "lights.json").read_text())
    lights = result.params.lights
    assert len(data["lights"]) == 6
    for i, e in enumerate(data["lights"]):
        assert e["type"] == "PointLight" and e["falloff"] == {"type": "Isotropic"}
        np.testing.assert_allclose(e["position"], np.asarray(lights.position[i]), rtol=1e-6)
        np.testing.assert_allclose(e["intensity"], float(lights.intensity[i]), rtol=1e-6)
        np.testing.assert_allclose(e["attenuation"], np.asarray(lights.attenuation[i]))


def test_lights_json_walks_nested_falloff_and_static_fields():
    rig = L.stack(
        [
            L.PointLight((0.0, 0.0, 0.0), 2.0, falloff=L.PowerFalloff((0, 0, 1), 1.5)),
            L.PointLight((1.0, 0.0, 0.0), 3.0, falloff=L.PowerFalloff((0, 1, 1), 2.5)),
        ]
    )
    data = json.loads(json.dumps(outputs.lights_to_json(rig)))["lights"]
    assert [e["intensity"] for e in data] == [2.0, 3.0]
    assert data[1]["falloff"]["type"] == "PowerFalloff" and data[1]["falloff"]["exponent"] == 2.5
    np.testing.assert_allclose(data[1]["falloff"]["axis"], [0.0, 2**-0.5, 2**-0.5], rtol=1e-6)
    beam = L.stack([L.PointLight((0.0, 0.0, 0.0), falloff=L.BeamFalloff((0, 0, 1), 0.2, 0.5, profile="pbrt"))] * 2)
    assert outputs.lights_to_json(beam)["lights"][0]["falloff"]["profile"] == "pbrt"


def test_report_contents(out, fitted):
    _, cfg, result = fitted
    rep = json.loads((out / "report.json").read_text(), parse_constant=lambda c: pytest.fail(f"non-JSON {c}"))
    for key in ("metrics", "timing", "steps", "final_cost", "termination", "model", "init", "machine", "command"):
        assert key in rep, key
    for key in ("mean_angular_error_deg", "median_angular_error_deg", "depth_rmse", "albedo_rel_error"):
        assert isinstance(rep["metrics"][key], float) and rep["metrics"][key] == pytest.approx(result.metrics[key])
    t = rep["timing"]
    assert t["load_s"] == 0.25 and t["total_s"] == pytest.approx(0.25 + result.timing["total_s"])
    assert t["compile_s"] == pytest.approx(result.timing["compile_s"]) and t["fit_s"] == pytest.approx(
        result.timing["fit_s"]
    )
    assert [s["name"] for s in rep["steps"]] == [s.name for s in result.stages]
    assert set(rep["steps"][0]) == {
        "name",
        "free",
        "solver",
        "steps",
        "result",
        "cost",
        "seconds",
        "compile_seconds",
        "outliers",
    }
    assert rep["final_cost"] == pytest.approx(result.stages[-1].cost)
    assert rep["termination"] == termination(result.stages)  # the worst stage's (test_termination_is_the_worst_stage)
    assert rep["model"]["light"] == "point" and rep["model"]["reflectance"] == "lambert"
    assert rep["init"]["init"] == "baseline"
    assert (
        rep["machine"]["cpu_count"] >= 1
        and rep["machine"]["versions"]["jax"]
        and rep["machine"]["versions"]["optimistix"]
    )
    assert set(FILES) <= set(rep["files"])
    assert config_from_dict(yaml.safe_load((out / "config.yaml").read_text())) == cfg


def test_refuses_existing_folder_and_leaves_it(fitted, tmp_path):
    scene, cfg, result = fitted
    d = tmp_path / "run"
    d.mkdir()
    (d / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError, match=r"output folder .*run exists: pass --overwrite or choose another --out"):
        outputs.write_outputs(result, scene, cfg, d)
    assert [p.name for p in d.iterdir()] == ["keep.txt"] and (d / "keep.txt").read_text() == "mine"
    assert not _leftovers(tmp_path, "run")


def test_overwrite_replaces_folder(fitted, tmp_path):
    scene, cfg, result = fitted
    d = tmp_path / "run"
    d.mkdir()
    (d / "old.txt").write_text("old")
    outputs.write_outputs(result, scene, cfg, d, overwrite=True)
    assert not (d / "old.txt").exists()
    assert all((d / f).is_file() for f in FILES)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_failure_mid_write_leaves_nothing(fitted, tmp_path, monkeypatch):
    scene, cfg, result = fitted

    def broken(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(outputs, "write_ply", broken)
    d = tmp_path / "run"
    with pytest.raises(RuntimeError, match="disk full"):
        outputs.write_outputs(result, scene, cfg, d)
    assert list(tmp_path.iterdir()) == []
    # with overwrite, a failed write keeps the old folder as it was
    d.mkdir()
    (d / "old.txt").write_text("old")
    with pytest.raises(RuntimeError, match="disk full"):
        outputs.write_outputs(result, scene, cfg, d, overwrite=True)
    assert [p.name for p in tmp_path.iterdir()] == ["run"] and [p.name for p in d.iterdir()] == ["old.txt"]


def test_png_and_ply_switches(fitted, tmp_path):
    scene, cfg, result = fitted
    off = cfg.model_copy(update={"output": cfg.output.model_copy(update={"png": False, "ply": False})})
    d = outputs.write_outputs(result, scene, off, tmp_path / "run")
    names = {p.name for p in d.iterdir()}
    assert names == set(FILES) - set(PNGS) - {"mesh.ply"}


def test_write_images_npy(tmp_path):
    rng = np.random.default_rng(0)
    images = rng.uniform(0.0, 2.0, (6, 10, 12)).astype(np.float32)
    d = outputs.write_images_npy(images, tmp_path / "render")
    np.testing.assert_array_equal(np.load(d / "images.npy"), images)
    sheet = iio.imread(d / "images.png")
    assert sheet.shape == (2 * 10 + 2, 3 * 12 + 2 * 2)  # 3 columns, 2 rows, 2-pixel gaps
    assert sheet.max() == 255 and sheet[10:12].max() == 0  # 99th percentile → white; gap black
    with pytest.raises(FileExistsError, match="exists: pass --overwrite"):
        outputs.write_images_npy(images, d)
    rgb = rng.uniform(0.0, 1.0, (20, 8, 8, 3)).astype(np.float32)
    outputs.write_images_npy(rgb, d, overwrite=True)
    assert iio.imread(d / "images.png").shape == (4 * 8 + 3 * 2, 4 * 8 + 3 * 2, 3)  # 16 shown
    assert sorted(p.name for p in tmp_path.iterdir()) == ["render"]
    with pytest.raises(ValueError, match="images must be"):
        outputs.write_images_npy(images[0], tmp_path / "bad")


def test_colour_specular_orthographic_without_ground_truth(tmp_path):
    """No fit needed: an RGB, specular result on an orthographic camera with no ground truth
    and no solver stages (the baseline method)."""
    from sfs_jax.fitting import FitResult
    from sfs_jax.model.camera import OrthographicCamera
    from sfs_jax.model.reflectance import Material
    from sfs_jax.model.render import SceneParams
    from sfs_jax.scene import Scene

    h, w, k = 9, 11, 4
    mask = np.zeros((h, w), bool)
    mask[2:7, 3:9] = True
    rng = np.random.default_rng(1)
    depth = np.full((h, w), 2.0, np.float32)
    normals = np.broadcast_to(np.array([0.0, 0.0, -1.0], np.float32), (h, w, 3))
    albedo = rng.uniform(0.2, 0.8, (h, w, 3)).astype(np.float32)
    spec = np.full((h, w), 0.3, np.float32)
    images = rng.uniform(0.0, 1.0, (k, h, w, 3)).astype(np.float32)
    lights = L.stack([L.DirectionalLight((np.sin(a), 0.0, -np.cos(a)), 1.0) for a in np.linspace(0.1, 0.6, k)])
    scene = Scene(images, mask, OrthographicCamera(0.1, (w - 1) / 2, (h - 1) / 2), lights, name="flat")
    params = SceneParams(jnp.asarray(depth), Material(albedo, 0.3, 10.0, lobe="blinn_phong"), lights, jnp.ones(k))
    result = FitResult(
        params,
        depth,
        normals,
        albedo,
        spec,
        images + 0.1,
        [],
        {"init_s": 0.1, "fit_s": 0.0, "compile_s": 0.0, "total_s": 0.2},
        {"light": "directional", "reflectance": "blinn_phong"},
        {},
        {},
    )
    cfg = config_from_dict({})
    d = outputs.write_outputs(result, scene, cfg, tmp_path / "run")
    assert not (d / "angular_error.png").exists()
    a = np.load(d / "albedo.npy")
    assert a.shape == (h, w, 3)
    np.testing.assert_array_equal(np.isnan(a).all(-1), ~mask)
    np.testing.assert_array_equal(np.load(d / "specular.npy")[mask], np.float32(0.3))
    assert iio.imread(d / "albedo.png").shape == (h, w, 3)
    ply, _ = read_ply(d / "mesh.ply")
    assert len(ply["vertex"]) == mask.sum() and len(ply["face"]) == 2 * 4 * 5
    np.testing.assert_allclose(ply["vertex"]["x"][:6], 0.1 * (np.arange(3, 9) - (w - 1) / 2), rtol=1e-6)
    rep = json.loads((d / "report.json").read_text())
    assert rep["steps"] == [] and rep["final_cost"] is None and rep["metrics"] == {}
    assert "load_s" not in rep["timing"] and rep["timing"]["total_s"] == 0.2
    lj = json.loads((d / "lights.json").read_text())["lights"]
    assert [e["type"] for e in lj] == ["DirectionalLight"] * k
    np.testing.assert_allclose(lj[0]["direction"], [np.sin(0.1), 0.0, -np.cos(0.1)], rtol=1e-6)


def test_termination_is_the_worst_stage():
    """A first stage that hit max steps is not reported as converged because the last one was."""

    def stage(name, result):
        return StageReport(name, ["depth"], "lm", 3, result, 1.0, 0.1, 0.0, 0.0)

    ok = termination([stage("l2", "successful"), stage("robust", "successful")])
    assert ok == {"converged": True, "result": "successful", "stages": []}
    bad = termination([stage("l2", "nonlinear_max_steps_reached"), stage("robust", "successful")])
    assert bad == {"converged": False, "result": "nonlinear_max_steps_reached", "stages": ["l2"]}
