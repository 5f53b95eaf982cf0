"""Intrinsics files (3×3 text, OpenCV FileStorage YAML/XML, COLMAP cameras.txt), the folder
format's camera and mask keys, and the one-line errors for bad calibration input."""

from __future__ import annotations

import logging

import imageio.v3 as iio
import numpy as np
import pytest
import yaml

from sfs_jax.config import config_from_dict
from sfs_jax.io.folder import load_folder
from sfs_jax.io.intrinsics import (
    COLMAP_MODELS,
    check_image_size,
    distortion_from_list,
    read_intrinsics,
)
from sfs_jax.io.load import load_scene
from sfs_jax.scene import DataError
from sfs_jax.synthetic import make_scene

K = np.array([[812.5, 0.0, 319.25], [0.0, 809.75, 241.5], [0.0, 0.0, 1.0]])
# an 8-coefficient (rational model) calibration, OpenCV's order k1 k2 p1 p2 k3 k4 k5 k6
D8 = [0.21, -0.05, 1e-3, -5e-4, 0.002, 0.3, -0.02, 0.004]

OPENCV_YAML = """%YAML:1.0
---
calibration_time: "Thu 17 Dec 2026 10:00:00 UTC"
image_width: 640
image_height: 480
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 8.1250000000000000e+02, 0., 3.1925000000000000e+02, 0.,
       8.0975000000000000e+02, 2.4150000000000000e+02, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 8
   dt: d
   data: [ 2.1000000000000000e-01, -5.0000000000000003e-02,
       1.0000000000000000e-03, -5.0000000000000001e-04,
       2.0000000000000000e-03, 2.9999999999999999e-01,
       -2.0000000000000000e-02, 4.0000000000000001e-03 ]
avg_reprojection_error: 2.1e-01
"""

OPENCV_XML = """<?xml version="1.0"?>
<opencv_storage>
<image_width>640</image_width>
<image_height>480</image_height>
<camera_matrix type_id="opencv-matrix">
  <rows>3</rows>
  <cols>3</cols>
  <dt>d</dt>
  <data>
    8.1250000000000000e+02 0. 3.1925000000000000e+02 0.
    8.0975000000000000e+02 2.4150000000000000e+02 0. 0. 1.</data></camera_matrix>
<distortion_coefficients type_id="opencv-matrix">
  <rows>8</rows>
  <cols>1</cols>
  <dt>d</dt>
  <data>
    0.21 -0.05 1.0e-03 -5.0e-04 2.0e-03 0.3 -0.02 4.0e-03</data></distortion_coefficients>
</opencv_storage>
"""

COLMAP_HEADER = "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"


def one_line_error(fn, *match):
    """``fn()`` raises one DataError whose single line contains every string of ``match``."""
    with pytest.raises(DataError) as err:
        fn()
    msg = str(err.value)
    assert "\n" not in msg, msg
    for m in match:
        assert m in msg, (m, msg)
    return msg


def coefficients(camera):
    return [float(c) for c in camera.distortion.coefficients]


# --------------------------------------------------------------------------- the four formats


def test_opencv_yaml_with_rational_distortion(tmp_path):
    p = tmp_path / "calib.yml"
    p.write_text(OPENCV_YAML)
    intr = read_intrinsics(p)
    assert (intr.fx, intr.fy, intr.cx, intr.cy) == (812.5, 809.75, 319.25, 241.5)
    assert intr.size == (640, 480)
    cam = intr.camera()
    np.testing.assert_allclose(coefficients(cam), D8, rtol=1e-15)  # all 8, none cut off
    np.testing.assert_allclose(np.asarray(cam.K), K, rtol=0)


def test_opencv_xml_matches_yaml(tmp_path):
    (tmp_path / "calib.xml").write_text(OPENCV_XML)
    (tmp_path / "calib.yaml").write_text(OPENCV_YAML)
    a, b = read_intrinsics(tmp_path / "calib.xml"), read_intrinsics(tmp_path / "calib.yaml")
    assert (a.fx, a.fy, a.cx, a.cy, a.size) == (b.fx, b.fy, b.cx, b.cy, b.size)
    np.testing.assert_allclose(a.distortion, b.distortion, rtol=1e-15)


def test_format_is_told_by_content(tmp_path):
    """A FileStorage file under another name is still read as one (the header decides)."""
    (tmp_path / "calib.txt").write_text(OPENCV_YAML)
    (tmp_path / "calib.dat").write_text(OPENCV_XML)
    assert read_intrinsics(tmp_path / "calib.txt").fx == 812.5
    assert read_intrinsics(tmp_path / "calib.dat").size == (640, 480)


def test_text_matrix(tmp_path):
    np.savetxt(tmp_path / "K.txt", K)
    intr = read_intrinsics(tmp_path / "K.txt")
    assert (intr.fx, intr.fy, intr.cx, intr.cy, intr.size) == (812.5, 809.75, 319.25, 241.5, None)
    assert intr.camera().distortion.is_identity


COLMAP_CASES = {
    "SIMPLE_PINHOLE": ([800.0, 320.5, 240.5], (800.0, 800.0), {}),
    "PINHOLE": ([800.0, 805.0, 320.5, 240.5], (800.0, 805.0), {}),
    "SIMPLE_RADIAL": ([800.0, 320.5, 240.5, -0.07], (800.0, 800.0), {"k1": -0.07}),
    "RADIAL": ([800.0, 320.5, 240.5, -0.07, 0.01], (800.0, 800.0), {"k1": -0.07, "k2": 0.01}),
    "OPENCV": (
        [800.0, 805.0, 320.5, 240.5, -0.07, 0.01, 1e-3, -2e-3],
        (800.0, 805.0),
        {"k1": -0.07, "k2": 0.01, "p1": 1e-3, "p2": -2e-3},
    ),
    "FULL_OPENCV": (
        [800.0, 805.0, 320.5, 240.5, *D8],
        (800.0, 805.0),
        dict(zip(("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"), D8)),
    ),
}


@pytest.mark.parametrize("model", list(COLMAP_MODELS))
def test_colmap_models(tmp_path, model):
    params, (fx, fy), dist = COLMAP_CASES[model]
    p = tmp_path / "cameras.txt"
    p.write_text(
        COLMAP_HEADER + "# Number of cameras: 1\n" + f"1 {model} 640 480 " + " ".join(map(repr, params)) + "\n"
    )
    intr = read_intrinsics(p)
    assert (intr.fx, intr.fy, intr.size) == (fx, fy, (640, 480))
    # COLMAP's first pixel centre is (0.5, 0.5), ours (0, 0)
    assert (intr.cx, intr.cy) == (320.0, 240.0)
    cam = intr.camera()
    for name in ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"):
        assert float(getattr(cam.distortion, name)) == dist.get(name, 0.0), name


def test_colmap_camera_id(tmp_path):
    p = tmp_path / "cameras.txt"
    p.write_text(COLMAP_HEADER + "1 PINHOLE 640 480 800 800 320 240\n2 SIMPLE_PINHOLE 320 240 400 160 120\n")
    assert read_intrinsics(p, camera_id=2).fx == 400.0
    assert read_intrinsics(p, camera_id="1").fx == 800.0
    one_line_error(lambda: read_intrinsics(p), str(p), "2 cameras", "camera_id")
    one_line_error(lambda: read_intrinsics(p, camera_id=7), "no camera 7", "camera_id")


# --------------------------------------------------------------------------- distortion lists


def test_distortion_lists():
    d = distortion_from_list([0.1, -0.02, 1e-3, 2e-3], "x")  # OpenCV's 4: k1 k2 p1 p2
    assert (float(d.k1), float(d.p2), float(d.k3)) == (0.1, 2e-3, 0.0)
    # 12/14 coefficients whose thin-prism / tilt terms are zero are the rational model
    d = distortion_from_list(D8 + [0.0] * 6, "x")
    np.testing.assert_allclose([float(c) for c in d.coefficients], D8)
    one_line_error(lambda: distortion_from_list(D8 + [0.0, 1e-3, 0.0, 2e-4], "calib.yaml"), "calib.yaml", "s2, s4")
    one_line_error(lambda: distortion_from_list(D8 + [0.0] * 4 + [0.0, 0.01], "c.yaml"), "tau_y", "CALIB_TILTED_MODEL")
    one_line_error(lambda: distortion_from_list([0.0] * 15, "c.yaml"), "15", "at most 14")


# --------------------------------------------------------------------------- bad input, one line each


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


BAD = {
    "missing": (lambda t: t / "nope.yaml", ["nope.yaml", "not found"]),
    "not-3x3": (lambda t: _write(t, "K.txt", "800 0 320\n0 800 240\n"), ["K.txt", "3×3"]),
    "not-numbers": (lambda t: _write(t, "K.txt", "800 0 cx\n0 800 240\n0 0 1\n"), ["K.txt", "three rows"]),
    "skew": (lambda t: _write(t, "K.txt", "800 3 320\n0 800 240\n0 0 1\n"), ["K.txt", "skew"]),
    "not-K": (lambda t: _write(t, "K.txt", "800 0 320\n0 800 240\n0 1 1\n"), ["K.txt", "[[fx, 0, cx]"]),
    "rows-cols": (
        lambda t: _write(t, "c.yml", OPENCV_YAML.replace("rows: 3", "rows: 4")),
        ["c.yml", "4×3", "9 values"],
    ),
    "no-K": (
        lambda t: _write(t, "c.yml", "%YAML:1.0\n---\nimage_width: 640\n"),
        ["c.yml", "no camera matrix", "camera_matrix"],
    ),
    "yaml-syntax": (lambda t: _write(t, "c.yml", "%YAML:1.0\n---\nK: [1, 2\n"), ["c.yml", "fix its syntax"]),
    "xml-syntax": (lambda t: _write(t, "c.xml", "<opencv_storage><K>"), ["c.xml", "fix its syntax"]),
    "xml-root": (lambda t: _write(t, "c.xml", "<calib/>"), ["c.xml", "<opencv_storage>"]),
    "colmap-model": (
        lambda t: _write(t, "cameras.txt", "1 OPENCV_FISHEYE 640 480 800 800 320 240 0 0 0 0\n"),
        ["cameras.txt", "OPENCV_FISHEYE", "not supported", "FULL_OPENCV"],
    ),
    "colmap-count": (
        lambda t: _write(t, "cameras.txt", "1 OPENCV 640 480 800 800 320 240 0.1\n"),
        ["cameras.txt", "5 parameters", "takes 8", "fx fy cx cy k1 k2 p1 p2"],
    ),
    "thin-prism": (
        lambda t: _write(
            t,
            "c.yml",
            OPENCV_YAML.replace("cols: 8", "cols: 12").replace("4.0000000000000001e-03 ]", "4e-3, 0, 0, 1e-3, 0 ]"),
        ),
        ["c.yml", "s3", "not supported"],
    ),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_intrinsics_give_one_line(tmp_path, case):
    make, match = BAD[case]
    one_line_error(lambda: read_intrinsics(make(tmp_path)), *match)


def test_size_mismatch_names_both_sizes(tmp_path):
    p = tmp_path / "calib.yml"
    p.write_text(OPENCV_YAML)
    intr = read_intrinsics(p)
    check_image_size(intr, 480, 640)
    one_line_error(lambda: check_image_size(intr, 240, 320), "calib.yml", "640×480", "320×240", "rescale")


# --------------------------------------------------------------------------- the folder format


def sphere_folder(folder, lights_cfg=None, size=48, camera=True):
    """A folder capture of the synthetic sphere: 16-bit PNGs with a dim background and noise, a
    light file; returns the generated scene (whose mask is the true silhouette)."""
    s = make_scene("sphere", size=size, num_lights=6, light_type="directional", noise=0.005, seed=3)
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for k, im in enumerate(s.images):
        im = np.clip(0.03 + 0.8 * im + rng.normal(0, 0.005, im.shape), 0, 1)
        iio.imwrite(folder / f"im{k:02d}.png", np.round(im * 65535).astype(np.uint16))
    cfg = {"lights": [{"direction": [float(x) for x in d]} for d in np.asarray(s.lights.direction)]}
    cfg.update(lights_cfg or {})
    (folder / "lights.yaml").write_text(yaml.safe_dump(cfg))
    return s


def test_folder_camera_from_intrinsics_files(tmp_path):
    f = tmp_path / "cap"
    sphere_folder(f, {"camera": "calib.yaml"})
    (f / "calib.yaml").write_text(OPENCV_YAML.replace("640", "48").replace("480", "48"))
    cam = load_folder(f, mask="none").camera
    assert not cam.orthographic and float(cam.fx) == 812.5
    np.testing.assert_allclose(coefficients(cam), D8, rtol=1e-15)

    (f / "cameras.txt").write_text(COLMAP_HEADER + "3 PINHOLE 48 48 100 101 24 24\n")
    lights = yaml.safe_load((f / "lights.yaml").read_text())
    lights["camera"] = {"file": "cameras.txt", "camera_id": 3}
    (f / "lights.yaml").write_text(yaml.safe_dump(lights))
    cam = load_folder(f, mask="none").camera
    assert (float(cam.fx), float(cam.fy), float(cam.cx)) == (100.0, 101.0, 23.5)

    (f / "cameras.txt").write_text("3 PINHOLE 640 480 100 101 24 24\n")
    one_line_error(lambda: load_folder(f, mask="none"), "cameras.txt", "640×480", "48×48")


def test_config_intrinsics_and_mask_keys(tmp_path):
    f = tmp_path / "cap"
    sphere_folder(f)
    np.savetxt(f / "K.txt", [[90.0, 0, 23.5], [0, 90.0, 23.5], [0, 0, 1]])
    cfg = config_from_dict({"data": {"format": "folder", "path": str(f), "intrinsics": "K.txt", "mask": "NONE"}})
    assert cfg.data.mask == "none"
    s = load_scene(cfg)
    assert float(s.camera.fx) == 90.0 and s.mask.all() and s.meta["mask"] == "none"
    # the light file and the config both giving the camera: refused, naming both
    lights = yaml.safe_load((f / "lights.yaml").read_text())
    (f / "lights.yaml").write_text(yaml.safe_dump({**lights, "camera": "K.txt"}))
    one_line_error(lambda: load_scene(cfg), "data.intrinsics", "lights.yaml", "remove one")
    with pytest.raises(ValueError, match="data.intrinsics must not be empty"):
        config_from_dict({"data": {"format": "folder", "path": str(f), "intrinsics": " "}})


class Notices(logging.Handler):
    def __init__(self):
        super().__init__(logging.WARNING)
        self.lines = []

    def emit(self, record):
        self.lines.append(record.getMessage())


@pytest.fixture
def notices():
    h = Notices()
    log = logging.getLogger("sfs_jax")
    log.addHandler(h)
    yield h.lines
    log.removeHandler(h)


def iou(a, b):
    return (a & b).sum() / (a | b).sum()


def test_folder_without_mask_computes_one_with_a_notice(tmp_path, notices):
    f = tmp_path / "cap"
    truth = sphere_folder(f).mask
    s = load_folder(f)
    assert iou(s.mask, truth) > 0.95 and not s.mask.all()
    assert s.meta["mask"] == "auto (no mask file)"
    assert len(notices) == 1 and "\n" not in notices[0]
    assert "no mask file; computed one" in notices[0] and "mask.png" in notices[0] and "data.mask" in notices[0]


def test_folder_mask_keys(tmp_path, notices):
    f = tmp_path / "cap"
    truth = sphere_folder(f, {"mask": "auto"}).mask
    s = load_folder(f)
    assert iou(s.mask, truth) > 0.95 and s.meta["mask"] == "auto" and not notices  # asked for: no notice
    assert load_folder(f, mask="none").mask.all()  # the config's data.mask overrides the light file's
    half = np.zeros_like(truth)
    half[:, :24] = True
    iio.imwrite(f / "half.png", (half * 255).astype(np.uint8))
    s = load_folder(f, mask="half.png")
    np.testing.assert_array_equal(s.mask, half)
    assert len(s.images) == 6  # half.png is the mask, not an image
    (f / "half.png").unlink()
    iio.imwrite(f / "mask.png", (truth * 255).astype(np.uint8))
    s = load_folder(f, mask=None)
    assert s.meta["mask"] == "auto" and len(s.images) == 6  # mask.png never counts as an image
    one_line_error(lambda: load_folder(f, mask="missing.png"), "missing.png", "not found")


def test_uniform_images_fall_back_to_every_pixel(tmp_path, notices):
    f = tmp_path / "flat"
    f.mkdir()
    for k in range(2):
        iio.imwrite(f / f"{k}.png", np.full((6, 7), 1000 * (k + 1), np.uint16))
    (f / "lights.yaml").write_text(yaml.safe_dump({"lights": [{"direction": [0, 0, -1]}] * 2}))
    assert load_folder(f).mask.all()
    assert len(notices) == 1 and "fitting every pixel" in notices[0]
    one_line_error(lambda: load_folder(f, mask="auto"), "auto found no object", "mask: none")
