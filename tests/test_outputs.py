"""Output folder: arrays, lights, images other tools open, mesh, config and report of a real
(tiny) fit, read back with independent readers (Pillow, pypng, tifffile, OpenEXR, a plain PLY
parser); the folder checked before a run, written atomically, cleaned up after a kill."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import imageio.v3 as iio
import jax.numpy as jnp
import numpy as np
import png
import pytest
import tifffile
import yaml
from PIL import Image

from sfs_jax import lights as L
from sfs_jax import outputs
from sfs_jax.apps import cli
from sfs_jax.apps.cli import main
from sfs_jax.config import DEMO_CONFIG, config_from_dict
from sfs_jax.errors import OutputPathError
from sfs_jax.fitting import fit_scene
from sfs_jax.fitting.stages import StageReport
from sfs_jax.model.camera import backproject
from sfs_jax.outputs import writers
from sfs_jax.synthetic import make_scene

try:
    import OpenEXR  # the optional [exr] extra: depth.exr is checked where it is installed
except ImportError:  # pragma: no cover
    OpenEXR = None

ARRAYS = ("depth.npy", "normals.npy", "albedo.npy", "specular.npy")
PNGS = ("normals.png", "albedo.png", "depth.png", "residuals.png", "angular_error.png")
FLOATS = ("depth.tiff",) + (("depth.exr",) if OpenEXR else ())
FILES = ARRAYS + PNGS + FLOATS + ("mask.png", "lights.json", "mesh.ply", "config.yaml", "report.json")
DEMO = str(DEMO_CONFIG)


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
    assert iio.imread(out / "normals.png").shape == (h, w, 4)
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
    """The default frame is OpenGL's: the OpenCV points with y and z negated, z < 0 (in front
    of a viewer at the origin looking down −z), faces wound towards the viewer."""
    scene, _, result = fitted
    m = scene.mask
    ply, comments = read_ply(out / "mesh.ply")
    vert, face = ply["vertex"], ply["face"]
    assert any(c.startswith("frame opengl: x right, y up, z towards the viewer") for c in comments)
    assert len(vert) == int(m.sum())
    blocks = int(np.sum(m[:-1, :-1] & m[:-1, 1:] & m[1:, :-1] & m[1:, 1:]))
    assert len(face) == 2 * blocks > 0
    assert np.all(face["n"] == 3)
    idx = face["vertex_indices"]
    assert idx.min() >= 0 and idx.max() < len(vert)
    xyz = np.stack([vert["x"], vert["y"], vert["z"]], -1).astype(np.float64)
    expect = np.asarray(backproject(scene.camera, jnp.asarray(result.depth)))[m] * [1.0, -1.0, -1.0]
    np.testing.assert_allclose(xyz, expect, rtol=1e-6)
    assert np.all(xyz[:, 2] < 0)
    p0, p1, p2 = xyz[idx[:, 0]], xyz[idx[:, 1]], xyz[idx[:, 2]]
    face_n = np.cross(p1 - p0, p2 - p0)
    assert np.all(np.sum(face_n * (p0 + p1 + p2), -1) < 0)  # wound towards the viewer at the origin
    n = np.stack([vert["nx"], vert["ny"], vert["nz"]], -1)
    np.testing.assert_allclose(n, np.asarray(result.normals)[m] * [1.0, -1.0, -1.0], rtol=1e-6)
    assert np.all(np.sum(face_n * n[idx[:, 0]], -1) > 0)  # the winding agrees with the normals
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
    assert rep["termination"] == outputs.fit_termination(result.stages)  # (test_termination_lists_every_stage)
    assert [s["name"] for s in rep["termination"]["per_stage"]] == [s.name for s in result.stages]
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

    monkeypatch.setattr(writers, "write_ply", broken)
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
    assert names == set(FILES) - set(PNGS) - {"mesh.ply"}  # mask.png and depth.tiff stay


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


def _stage(name, result):
    return StageReport(name, ["depth"], "lm", 3, result, 1.0, 0.1, 0.0, 0.0)


def test_termination_lists_every_stage():
    """A first stage that hit max steps is not reported as converged because the last one was."""
    ok = outputs.fit_termination([_stage("l2", "successful"), _stage("robust", "successful")])
    assert ok["converged"] is True and ok["result"] == "successful" and ok["stages"] == []
    bad = outputs.fit_termination([_stage("l2", "nonlinear_max_steps_reached"), _stage("robust", "successful")])
    assert bad["converged"] is False and bad["result"] == "nonlinear_max_steps_reached" and bad["stages"] == ["l2"]
    assert bad["per_stage"] == [
        {"name": "l2", "result": "nonlinear_max_steps_reached"},
        {"name": "robust", "result": "successful"},
    ]
    assert outputs.fit_termination([])["per_stage"] == []


# --------------------------------------------------------------------------- files other tools open


def test_mask_png(out, fitted):
    scene, _, _ = fitted
    with Image.open(out / "mask.png") as im:
        assert im.mode == "L"
        a = np.asarray(im)
    np.testing.assert_array_equal(a, np.where(scene.mask, 255, 0))


def _decode_normals(rgb, top):
    """RGB of normals.png back to OpenCV-frame unit normals (the inverse of its colouring)."""
    n = (rgb.astype(np.float64) / top * 2.0 - 1.0) * [1.0, -1.0, -1.0]
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def _angle_deg(a, b):
    """Angles between directions, atan2(|a×b|, a·b) in float64 (arccos loses small angles)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, -1)))


def test_normals_png_alpha_is_the_mask_and_8_bits_quantise_to_a_fifth_of_a_degree(out, fitted):
    scene, _, _ = fitted
    m = scene.mask
    with Image.open(out / "normals.png") as im:
        assert im.mode == "RGBA"
        rgba = np.asarray(im)
    np.testing.assert_array_equal(rgba[..., 3], np.where(m, 255, 0))
    err = _angle_deg(_decode_normals(rgba[..., :3][m], 255), np.load(out / "normals.npy")[m])
    assert 0.0 < err.mean() < 0.3 and err.max() < 0.5


def test_normals_png_16bit(fitted, tmp_path):
    scene, cfg, result = fitted
    cfg16 = cfg.model_copy(update={"output": cfg.output.model_copy(update={"normals_16bit": True})})
    d = outputs.write_outputs(result, scene, cfg16, tmp_path / "run")
    width, height, rows, info = png.Reader(filename=str(d / "normals.png")).asDirect()  # pypng, not our writer
    assert info["bitdepth"] == 16 and info["alpha"] and info["planes"] == 4
    rgba = np.vstack([np.asarray(r, np.uint16) for r in rows]).reshape(height, width, 4)
    m = scene.mask
    np.testing.assert_array_equal(rgba[..., 3], np.where(m, 65535, 0))
    err = _angle_deg(_decode_normals(rgba[..., :3][m], 65535), np.load(d / "normals.npy")[m])
    assert err.max() < 0.005


def test_depth_tiff_and_exr(out):
    depth = np.load(out / "depth.npy")
    z = tifffile.imread(out / "depth.tiff")
    assert z.dtype == np.float32 and z.shape == depth.shape
    np.testing.assert_array_equal(z, depth)  # NaN outside the mask included (equal_nan by default)
    assert np.isnan(z).any()
    if OpenEXR is None:  # pragma: no cover
        pytest.skip("OpenEXR (the [exr] extra) is not installed")
    with OpenEXR.File(str(out / "depth.exr")) as f:
        ch = f.channels()
        assert list(ch) == ["Z"]
        np.testing.assert_array_equal(ch["Z"].pixels, depth)


def test_without_openexr_no_exr_and_no_error(fitted, tmp_path, monkeypatch):
    scene, cfg, result = fitted
    monkeypatch.setitem(sys.modules, "OpenEXR", None)  # import OpenEXR raises ImportError
    d = outputs.write_outputs(result, scene, cfg, tmp_path / "run")
    assert (d / "depth.tiff").is_file() and not (d / "depth.exr").exists()
    assert "depth.exr" not in json.loads((d / "report.json").read_text())["files"]


def test_albedo_png_is_srgb_encoded(tmp_path):
    """Known linear values, half the pixels at the tone map's white (the 99th percentile is 1):
    0.5 → 0.7354, 0.18 → 0.4614, 0.002 → 0.02584 (linear segment), 1 → 1."""
    scene, result = _flat_result(albedo_values=(1.0, 0.5, 0.18, 0.002))
    d = outputs.write_outputs(result, scene, config_from_dict({}), tmp_path / "run")
    with Image.open(d / "albedo.png") as im:
        a = np.asarray(im)
    m = scene.mask
    expect = {1.0: 255, 0.5: 188, 0.18: 118, 0.002: 7}
    albedo = np.asarray(result.albedo)
    for linear, value in expect.items():
        px = a[m & (albedo == np.float32(linear))]
        assert px.size and np.all(px == value), (linear, np.unique(px))
    ply, _ = read_ply(d / "mesh.ply")  # the mesh shows the same colours
    assert set(np.unique(ply["vertex"]["red"])) == set(expect.values())


def test_mesh_frame_opencv(fitted, tmp_path):
    scene, cfg, result = fitted
    cv = cfg.model_copy(update={"output": cfg.output.model_copy(update={"mesh_frame": "opencv"})})
    d = outputs.write_outputs(result, scene, cv, tmp_path / "run")
    ply, comments = read_ply(d / "mesh.ply")
    assert any(c.startswith("frame opencv") for c in comments)
    vert, idx = ply["vertex"], ply["face"]["vertex_indices"]
    xyz = np.stack([vert["x"], vert["y"], vert["z"]], -1).astype(np.float64)
    m = scene.mask
    np.testing.assert_allclose(xyz, np.asarray(backproject(scene.camera, jnp.asarray(result.depth)))[m], rtol=1e-6)
    assert np.all(xyz[:, 2] > 0)
    p0, p1, p2 = xyz[idx[:, 0]], xyz[idx[:, 1]], xyz[idx[:, 2]]
    face_n = np.cross(p1 - p0, p2 - p0)
    n = np.stack([vert["nx"], vert["ny"], vert["nz"]], -1)
    assert np.all(np.sum(face_n * (p0 + p1 + p2), -1) < 0) and np.all(np.sum(face_n * n[idx[:, 0]], -1) > 0)
    with pytest.raises(ValueError, match="mesh_frame"):
        config_from_dict({"output": {"mesh_frame": "directx"}})


def test_integrate_takes_the_mask_from_the_normal_map(out, fitted, tmp_path, capsys):
    """``sfs-jax integrate RUN/normals.png`` integrates inside the PNG's alpha (as with
    ``--mask RUN/mask.png``), and ``RUN/normals.npy`` inside its finite pixels."""
    scene, _, _ = fitted
    m = scene.mask
    runs = {
        "alpha": ["integrate", str(out / "normals.png")],
        "mask": ["integrate", str(out / "normals.png"), "--mask", str(out / "mask.png")],
        "nan": ["integrate", str(out / "normals.npy"), "--frame", "opencv"],
    }
    depth = {}
    for name, argv in runs.items():
        assert main([*argv, "--out", str(tmp_path / name)]) == 0, capsys.readouterr().err
        depth[name] = np.load(tmp_path / name / "depth.npy")
        np.testing.assert_array_equal(np.isnan(depth[name]), ~m, err_msg=name)
        np.testing.assert_array_equal(tifffile.imread(tmp_path / name / "depth.tiff"), depth[name])
        assert len(read_ply(tmp_path / name / "mesh.ply")[0]["vertex"]) == m.sum()
    np.testing.assert_allclose(depth["alpha"], depth["mask"], rtol=1e-6)
    # the .npy's normals are unquantised: the same surface, up to the 8-bit quantisation
    z = depth["nan"][m] - depth["nan"][m].mean()
    za = depth["alpha"][m] - depth["alpha"][m].mean()
    assert np.abs(z - za).max() < 0.05 * np.ptp(z)


# --------------------------------------------------------------------------- the folder


def test_check_output_dir(tmp_path, monkeypatch):
    afile = tmp_path / "afile"
    afile.write_text("keep")
    with pytest.raises(OutputPathError, match=r"cannot create output folder .*afile/sub/deeper: .*afile is a file"):
        outputs.check_output_dir(afile / "sub" / "deeper")
    for overwrite in (False, True):  # a file is never replaced by a folder
        with pytest.raises(OutputPathError, match=r"output path .*afile is a file, not a folder"):
            outputs.check_output_dir(afile, overwrite)
    (tmp_path / "run").mkdir()
    with pytest.raises(FileExistsError, match="exists: pass --overwrite"):
        outputs.check_output_dir(tmp_path / "run")
    assert outputs.check_output_dir(tmp_path / "run", overwrite=True) == tmp_path / "run"
    assert outputs.check_output_dir(tmp_path / "new" / "deeper") == tmp_path / "new" / "deeper"
    assert not (tmp_path / "new").exists()  # checking creates nothing
    monkeypatch.setattr(os, "access", lambda path, mode: False)
    with pytest.raises(OutputPathError, match="is not writable; choose another --out or fix its permissions"):
        outputs.check_output_dir(tmp_path / "new")
    assert afile.read_text() == "keep"


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root writes into read-only folders")
def test_check_output_dir_read_only_parent(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir(mode=0o555)
    try:
        with pytest.raises(OutputPathError, match="not writable"):
            outputs.check_output_dir(ro / "run")
    finally:
        ro.chmod(0o755)


@pytest.mark.parametrize(
    "argv",
    [
        ["fit", DEMO],
        ["render", DEMO],
        ["integrate", "normals.png"],
        ["calibrate", "response", DEMO],
    ],
    ids=lambda a: a[0],
)
def test_cli_checks_the_output_path_before_loading(argv, tmp_path, capsys, monkeypatch):
    """``--out afile/sub`` and ``--out afile --overwrite`` fail at once (the command, which
    loads the data, is never started), with one line naming the path and the fix."""
    monkeypatch.setattr(cli, "_run", lambda *a: pytest.fail("the command ran before the output path was checked"))
    afile = tmp_path / "afile"
    afile.write_text("keep")
    for extra in (["--out", str(afile / "sub")], ["--out", str(afile), "--overwrite"]):
        assert main([*argv, *extra]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "afile is a file" in err and "choose another --out" in err, err
    assert afile.read_text() == "keep" and sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_folder_permissions_follow_the_umask(tmp_path):
    old = os.umask(0o027)
    try:
        with outputs.atomic_output_dir(tmp_path / "run") as d:
            (d / "a.txt").write_text("x")
    finally:
        os.umask(old)
    assert (tmp_path / "run").stat().st_mode & 0o777 == 0o750  # not mkdtemp's 0700
    assert (tmp_path / "run" / "a.txt").stat().st_mode & 0o777 == 0o640


def test_remove_partial_outputs_deletes_the_folder_being_written(tmp_path):
    with pytest.raises(FileNotFoundError):
        with outputs.atomic_output_dir(tmp_path / "run") as d:
            (d / "half.npy").write_bytes(b"...")
            assert d.name.startswith(".run.tmp-") and d.is_dir()
            assert outputs.remove_partial_outputs() == [d]  # what a SIGTERM handler calls
            assert not d.exists()
    assert list(tmp_path.iterdir()) == []
    assert outputs.remove_partial_outputs() == []


def test_remove_partial_outputs_puts_back_a_folder_moved_aside(tmp_path, monkeypatch):
    """A signal between moving the old folder aside and renaming the new one into place (an
    --overwrite): the old folder goes back, the new one goes."""
    d = tmp_path / "run"
    d.mkdir()
    (d / "old.txt").write_text("old")
    rename = os.rename
    calls = []

    def interrupted(src, dst):
        calls.append(Path(dst))
        if len(calls) == 2:  # tmp → run, after run was moved aside
            outputs.remove_partial_outputs()
            assert sorted(p.name for p in tmp_path.iterdir()) == ["run"] and (d / "old.txt").is_file()
            raise KeyboardInterrupt
        rename(src, dst)

    monkeypatch.setattr(os, "rename", interrupted)
    with pytest.raises(KeyboardInterrupt):
        with outputs.atomic_output_dir(d, overwrite=True) as t:
            (t / "new.txt").write_text("new")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"] and [p.name for p in d.iterdir()] == ["old.txt"]


def test_leftovers_of_a_killed_run_are_removed_on_the_next(tmp_path):
    stale = [tmp_path / ".run.tmp-999999999-abcd", tmp_path / ".run.tmp-k3j2"]  # dead pid; no pid
    alive = tmp_path / f".run.tmp-{os.getppid()}-x1y2"  # a run still writing
    others = [tmp_path / ".run.old-ab12", tmp_path / ".run2.tmp-1", tmp_path / "run.tmp-1"]
    for p in stale + [alive] + others:
        p.mkdir()
        (p / "depth.npy").write_bytes(b"...")
    with outputs.atomic_output_dir(tmp_path / "run") as d:
        (d / "a.txt").write_text("x")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["run", alive.name] + [p.name for p in others])


def _flat_result(albedo_values=(0.5,), k: int = 4):
    """A hand-made FitResult: a flat grey patch on an orthographic camera, no solver stages;
    the albedo cycles through ``albedo_values`` (the first on about half the pixels)."""
    from sfs_jax.fitting import FitResult
    from sfs_jax.model.camera import OrthographicCamera
    from sfs_jax.model.reflectance import Material
    from sfs_jax.model.render import SceneParams
    from sfs_jax.scene import Scene

    h, w = 10, 12
    mask = np.zeros((h, w), bool)
    mask[1:9, 2:10] = True
    vals = np.asarray(albedo_values, np.float32)
    cyc = np.concatenate([np.full(len(vals) - 1, vals[0]), vals[1:]]) if len(vals) > 1 else vals
    albedo = np.resize(cyc, h * w).reshape(h, w, 1).astype(np.float32)
    depth = np.full((h, w), 2.0, np.float32)
    normals = np.broadcast_to(np.array([0.0, 0.0, -1.0], np.float32), (h, w, 3))
    images = np.random.default_rng(2).uniform(0.0, 1.0, (k, h, w)).astype(np.float32)
    lights = L.stack([L.DirectionalLight((np.sin(a), 0.0, -np.cos(a)), 1.0) for a in np.linspace(0.1, 0.6, k)])
    scene = Scene(images, mask, OrthographicCamera(0.1, (w - 1) / 2, (h - 1) / 2), lights, name="flat")
    params = SceneParams(jnp.asarray(depth), Material(albedo[..., 0]), lights, jnp.ones(k))
    timing = {"init_s": 0.1, "fit_s": 0.0, "compile_s": 0.0, "total_s": 0.2}
    result = FitResult(params, depth, normals, albedo[..., 0], None, images, [], timing, {}, {}, {})
    return scene, result


def test_calibrate_response_writes_its_json_atomically(tmp_path, monkeypatch):
    """``calibrate response``'s response.json goes through the atomic folder: complete, with
    the folder's permissions; a failure while writing leaves no folder and no temporary one."""
    import argparse
    import types

    from sfs_jax.apps import commands

    scene, _ = _flat_result()
    cal = types.SimpleNamespace(
        gamma=2.2, per_channel=None, rms=0.01, rms_linear=0.05, n_pixels=100, circle=(5.0, 4.0, 3.0),
        gamma_check=2.21, check_cos=0.5, stable=lambda: True, intensities=np.ones(4),
    )  # fmt: skip
    monkeypatch.setattr(commands, "load_scene", lambda cfg: scene)
    monkeypatch.setattr(commands, "response_exponent_from_reference", lambda *a, **k: cal)
    cfg = config_from_dict({"data": {"format": "diligent", "path": str(tmp_path)}})
    args = argparse.Namespace(config="c.yaml", set=[], min_cos=0.2, erode=2, saturation=0.99, overwrite=False)
    out = tmp_path / "cal"
    assert commands.calibrate_response(args, cfg, out) == 0
    rep = json.loads((out / "response.json").read_text())
    assert rep["gamma"] == 2.2 and rep["pixels_used"] == 100 and rep["intensities"] == [1.0] * 4
    assert not _leftovers(tmp_path, "cal")
    monkeypatch.setattr(commands, "write_json", lambda *a: (_ for _ in ()).throw(OSError("disk full")))
    with pytest.raises(OSError, match="disk full"):
        commands.calibrate_response(args, cfg, tmp_path / "cal2")
    assert not (tmp_path / "cal2").exists() and not _leftovers(tmp_path, "cal2")
