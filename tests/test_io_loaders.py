"""Image reading (16-bit exactness), the DiLiGenT, UW and folder loaders, and their bad-input errors."""

from __future__ import annotations

import json
import shutil
import struct
import warnings
import zlib
from pathlib import Path

import numpy as np
import pytest

from sfs_jax.io.diligent import load_diligent
from sfs_jax.io.folder import load_folder
from sfs_jax.io.images import linearize, read_image, srgb_to_linear
from sfs_jax.io.uw_psm import load_uw_psm
from sfs_jax.model.lights import num_lights
from sfs_jax.scene import DataError

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
BALL = DATA / "diligent" / "ballPNG"
UW = DATA / "uw_psm"


def need(path: Path) -> Path:
    if not path.exists():
        pytest.skip("../shared/data not found (CI places it beside the clone)")
    return path


# --------------------------------------------------------------------------- an independent PNG encoder


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def _paeth(a, b, c):
    p = a + b - c
    pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
    return np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))


def write_png(path, img, filters=(0, 1, 2, 3, 4)):
    """Encode uint8/uint16 grey or RGB as PNG, row r filtered with ``filters[r % len]``: the PNG
    filters (spec §9) are encoded here from the raw bytes, vectorised, independently of any reader."""
    img = np.asarray(img)
    depth = 16 if img.dtype == np.uint16 else 8
    h, w = img.shape[:2]
    planes = 1 if img.ndim == 2 else img.shape[2]
    raw = img.astype(">u2").view(np.uint8) if depth == 16 else img.astype(np.uint8)
    raw = raw.reshape(h, -1).astype(np.int64)
    bpp = planes * depth // 8
    left = np.pad(raw, ((0, 0), (bpp, 0)))[:, :-bpp]
    up = np.pad(raw, ((1, 0), (0, 0)))[:-1]
    upleft = np.pad(up, ((0, 0), (bpp, 0)))[:, :-bpp]
    pred = {0: 0 * raw, 1: left, 2: up, 3: (left + up) // 2, 4: _paeth(left, up, upleft)}
    rows = []
    for r in range(h):
        f = filters[r % len(filters)]
        rows.append(bytes([f]) + ((raw[r] - pred[f][r]) % 256).astype(np.uint8).tobytes())
    color = {1: 0, 2: 4, 3: 2, 4: 6}[planes]
    ihdr = struct.pack(">IIBBBBB", w, h, depth, color, 0, 0, 0)
    Path(path).write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + _chunk(b"IHDR", ihdr)
        + _chunk(b"IDAT", zlib.compress(b"".join(rows)))
        + _chunk(b"IEND", b"")
    )


# --------------------------------------------------------------------------- images


def test_png16_rgb_read_exactly_for_every_filter(tmp_path):
    rng = np.random.default_rng(0)
    img = rng.integers(0, 65536, (23, 17, 3), dtype=np.uint16)
    write_png(tmp_path / "a.png", img)
    got = read_image(tmp_path / "a.png", as_float=False)
    assert got.dtype == np.uint16
    np.testing.assert_array_equal(got, img)
    f = read_image(tmp_path / "a.png")
    assert f.dtype == np.float32
    np.testing.assert_allclose(f, img / 65535.0, atol=1e-7)


def test_png16_grey_and_png8_read_exactly(tmp_path):
    rng = np.random.default_rng(1)
    g16 = rng.integers(0, 65536, (9, 11), dtype=np.uint16)
    c8 = rng.integers(0, 256, (9, 11, 3), dtype=np.uint8)
    write_png(tmp_path / "g.png", g16)
    write_png(tmp_path / "c.png", c8)
    np.testing.assert_array_equal(read_image(tmp_path / "g.png", as_float=False), g16)
    np.testing.assert_array_equal(read_image(tmp_path / "c.png", as_float=False), c8)


def test_png16_with_alpha(tmp_path):
    rng = np.random.default_rng(4)
    rgba = rng.integers(0, 65536, (6, 5, 4), dtype=np.uint16)
    write_png(tmp_path / "rgba.png", rgba)
    np.testing.assert_array_equal(read_image(tmp_path / "rgba.png", as_float=False), rgba[..., :3])
    la = rng.integers(0, 65536, (6, 5, 2), dtype=np.uint16)
    write_png(tmp_path / "la.png", la)
    np.testing.assert_array_equal(read_image(tmp_path / "la.png", as_float=False), la[..., 0])


def test_diligent_png_keeps_16_bits():
    p = need(BALL) / "001.png"
    a = read_image(p, as_float=False)
    assert a.dtype == np.uint16 and a.shape == (512, 612, 3)
    assert np.unique(a).size > 256
    assert np.any(a % 257 != 0)  # not 8-bit values scaled up
    png = pytest.importorskip("png")  # pypng: a pure-Python decoder, another way to decode
    w, h, rows, info = png.Reader(filename=str(p)).asDirect()
    ref = np.vstack([np.asarray(r, np.uint16) for r in rows]).reshape(h, w, 3)
    np.testing.assert_array_equal(a, ref)


def test_eight_bit_png_where_16_expected_warns(tmp_path):
    write_png(tmp_path / "x.png", np.full((4, 4, 3), 7, np.uint8))
    with pytest.warns(UserWarning, match="8-bit PNG where 16 bits"):
        read_image(tmp_path / "x.png", expect_16bit=True)


def test_tga_tiff_jpeg(tmp_path):
    import imageio.v3 as iio
    import tifffile

    rng = np.random.default_rng(2)
    c8 = rng.integers(0, 256, (12, 10, 3), dtype=np.uint8)
    iio.imwrite(tmp_path / "a.tga", c8, plugin="pillow")
    np.testing.assert_array_equal(read_image(tmp_path / "a.tga", as_float=False), c8)
    t16 = rng.integers(0, 65536, (12, 10, 3), dtype=np.uint16)
    tifffile.imwrite(tmp_path / "a.tif", t16)
    np.testing.assert_array_equal(read_image(tmp_path / "a.tif", as_float=False), t16)
    tf = rng.random((12, 10)).astype(np.float32) * 3.0  # float TIFF: linear radiance, kept as is
    tifffile.imwrite(tmp_path / "f.tiff", tf)
    np.testing.assert_array_equal(read_image(tmp_path / "f.tiff"), tf)
    smooth = np.tile(np.linspace(0, 255, 10, dtype=np.uint8), (12, 1))
    iio.imwrite(tmp_path / "a.jpg", np.stack([smooth] * 3, -1), plugin="pillow", quality=95)
    np.testing.assert_allclose(read_image(tmp_path / "a.jpg")[..., 0], smooth / 255.0, atol=0.03)


def test_missing_and_bad_image_files(tmp_path):
    with pytest.raises(DataError, match="nope.png"):
        read_image(tmp_path / "nope.png")
    (tmp_path / "bad.png").write_bytes(b"not a png at all, sorry")
    with pytest.raises(DataError, match="bad.png"):
        read_image(tmp_path / "bad.png")
    (tmp_path / "bad.exr").write_bytes(b"not an exr")
    with pytest.raises(DataError, match="bad.exr: the file is truncated or corrupt"):
        read_image(tmp_path / "bad.exr")


def test_linearize():
    c = np.linspace(0, 1, 11, dtype=np.float32)
    np.testing.assert_allclose(linearize(c ** (1 / 2.2), gamma=2.2), c, atol=1e-6)
    # sRGB: the encoding curve inverted numerically
    lin = np.linspace(0, 1, 101)
    enc = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * lin ** (1 / 2.4) - 0.055)
    np.testing.assert_allclose(srgb_to_linear(enc), lin, atol=1e-9)
    np.testing.assert_allclose(linearize(enc, gamma="srgb"), lin, atol=1e-6)
    table = np.linspace(0, 1, 256) ** 2  # inverse response c -> c²
    np.testing.assert_allclose(linearize(c, response=table), c**2, atol=2e-5)
    np.testing.assert_array_equal(linearize(c), c)
    with pytest.raises(ValueError, match="gamma"):
        linearize(c, gamma=-1.0)
    with pytest.raises(ValueError, match="increasing"):
        linearize(c, response=[1.0, 0.5, 0.0])


# --------------------------------------------------------------------------- DiLiGenT


@pytest.fixture(scope="module")
def ball():
    return load_diligent(need(BALL))


def _least_squares_normals(images, lights, mask):
    """Woodham: G = (LᵀL)⁻¹ LᵀI per pixel, n = G/|G| (grey images: mean of RGB)."""
    I = images.mean(-1)[:, mask] if images.ndim == 4 else images[:, mask]
    G = np.linalg.lstsq(np.asarray(lights, np.float64), I.astype(np.float64), rcond=None)[0]
    return (G / np.linalg.norm(G, axis=0)).T


def _angular_error_deg(n, ref):
    return np.degrees(np.arccos(np.clip((n * ref).sum(-1), -1.0, 1.0)))


@pytest.mark.shared_data
def test_diligent_ball_layout_and_frame(ball):
    assert ball.images.shape == (96, 512, 612, 3) and ball.images.dtype == np.float32
    assert num_lights(ball.lights) == 96 and ball.mask.shape == (512, 612)
    L = np.asarray(ball.lights.direction)
    np.testing.assert_allclose(np.linalg.norm(L, axis=1), 1.0, atol=1e-6)
    assert np.all(L[:, 2] < 0)  # lights on the camera side: -z in OpenCV
    n = ball.truth.normals[ball.mask]
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    assert np.all(n[:, 2] <= 0) and np.mean(n[:, 2] < -0.05) > 0.99  # facing the camera (rim: n_z = 0)
    # centre of the ball faces the camera, and the normals point away from the centre in the image
    v, u = np.nonzero(ball.mask)
    cu, cv = u.mean(), v.mean()
    centre = ball.truth.normals[int(round(cv)), int(round(cu))]
    assert centre[2] < -0.99
    assert np.corrcoef(u - cu, n[:, 0])[0, 1] > 0.95  # x right
    assert np.corrcoef(v - cv, n[:, 1])[0, 1] > 0.95  # y down

    # shading follows n·l with the GT normals, and not with lights mirrored top to bottom
    def median_corr(lights):
        return np.median(
            [np.corrcoef(np.maximum(n @ l, 0.0), im.mean(-1)[ball.mask])[0, 1] for l, im in zip(lights, ball.images)]
        )

    right, mirrored = median_corr(L), median_corr(L * [1, -1, 1])
    assert right > 0.8 and right > mirrored + 0.15, (right, mirrored)


@pytest.mark.shared_data
def test_diligent_ball_least_squares_error_16_vs_8_bit(ball):
    """The loader's integrity test: LS photometric stereo on the 16-bit images gets near the
    published 4.10°; the same images truncated to 8 bits (what an 8-bit reader returns) are worse."""
    L = np.asarray(ball.lights.direction)
    gt = ball.truth.normals[ball.mask]
    err16 = _angular_error_deg(_least_squares_normals(ball.images, L, ball.mask), gt).mean()
    intens = ball.meta["light_intensities"][:, None, None, :].astype(np.float32)
    raw16 = np.round(ball.images * intens * 65535.0)
    as8 = np.floor(raw16 / 256.0) / 255.0 / intens  # the high byte, as Pillow's 8-bit read keeps
    err8 = _angular_error_deg(_least_squares_normals(as8, L, ball.mask), gt).mean()
    assert 4.0 < err16 < 4.4, err16
    assert err8 > err16 + 0.2, (err8, err16)


@pytest.mark.shared_data
def test_diligent_skip_keeps_lights_paired():
    folder = need(BALL)
    dirs = np.loadtxt(folder / "light_directions.txt")
    s = load_diligent(folder, skip=list(range(90)) + ["096.png"])
    assert s.num_images == 5 and num_lights(s.lights) == 5
    assert s.meta["filenames"] == ["091.png", "092.png", "093.png", "094.png", "095.png"]
    d = dirs[90] / np.linalg.norm(dirs[90])
    np.testing.assert_allclose(np.asarray(s.lights.direction[0]), d * [1, -1, -1], atol=1e-6)
    with pytest.raises(DataError, match="skip"):
        load_diligent(folder, skip=[96])


def _mini_diligent(folder: Path, k=3, h=8, w=10):
    """A tiny folder in DiLiGenT's layout (16-bit PNGs written by the test's own encoder)."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(3)
    names = [f"{i:03d}.png" for i in range(1, k + 1)]
    for n in names:
        write_png(folder / n, rng.integers(1000, 60000, (h, w, 3), dtype=np.uint16))
    (folder / "filenames.txt").write_text("\n".join(names) + "\n")
    d = rng.normal(size=(k, 3))
    d[:, 2] = np.abs(d[:, 2]) + 1
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    np.savetxt(folder / "light_directions.txt", d, fmt="%.6f")
    np.savetxt(folder / "light_intensities.txt", np.ones((k, 3)) * [1.0, 2.0, 4.0], fmt="%.4f")
    m = np.zeros((h, w, 3), np.uint8)
    m[2:6, 3:8] = 255
    write_png(folder / "mask.png", m)
    return folder


def _snapshot(folder: Path):
    return sorted((p.name, p.stat().st_size, p.stat().st_mtime_ns) for p in folder.iterdir())


def test_diligent_layout_synthetic_loads(tmp_path):
    f = _mini_diligent(tmp_path / "obj")
    s = load_diligent(f)
    raw = read_image(f / "002.png")
    np.testing.assert_allclose(s.images[1], raw / np.array([1.0, 2.0, 4.0], np.float32), rtol=1e-6)
    assert (s.truth is None or s.truth.normals is None) and s.mask.sum() == 20


@pytest.mark.parametrize(
    "break_it, error",
    [
        (lambda f: (f / "002.png").unlink(), "002.png"),
        (lambda f: (f / "mask.png").unlink(), "mask"),
        (lambda f: (f / "light_intensities.txt").write_text("1 1 1\n1 1 1\n"), "one light per image"),
        (lambda f: (f / "light_directions.txt").write_text("0 0 1\nnan 0 1\n0 1 1\n"), "NaN"),
        (lambda f: (f / "light_directions.txt").write_text("0 0 1\n0 0 0\n0 1 1\n"), "zero"),
        (lambda f: write_png(f / "003.png", np.zeros((8, 9, 3), np.uint16)), "003.png"),
        (lambda f: write_png(f / "mask.png", np.zeros((8, 10, 3), np.uint8)), "no pixels"),
        (lambda f: write_png(f / "mask.png", np.full((7, 10, 3), 255, np.uint8)), "size"),
    ],
    ids=[
        "missing-image",
        "missing-mask",
        "light-count",
        "nan-light",
        "zero-light",
        "size-mismatch",
        "empty-mask",
        "mask-size",
    ],
)
def test_diligent_bad_input(tmp_path, break_it, error):
    f = _mini_diligent(tmp_path / "obj")
    break_it(f)
    before = _snapshot(f)
    with pytest.raises(DataError, match=error):
        load_diligent(f)
    assert _snapshot(f) == before  # nothing written


def test_diligent_warns_on_8bit_and_non_unit(tmp_path):
    f = _mini_diligent(tmp_path / "obj")
    write_png(f / "001.png", np.full((8, 10, 3), 100, np.uint8))
    (f / "light_directions.txt").write_text("0 0 2\n0 1 1\n0.1 0 1\n")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        s = load_diligent(f)
    msgs = " ".join(str(w.message) for w in caught)
    assert "001.png is an 8-bit PNG" in msgs and "not unit length" in msgs
    np.testing.assert_allclose(np.linalg.norm(np.asarray(s.lights.direction), axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(s.lights.direction[0]), [0, 0, -1], atol=1e-6)


# --------------------------------------------------------------------------- UW


@pytest.mark.shared_data
def test_uw_gray_least_squares_against_fitted_sphere():
    s = load_uw_psm(need(UW), "gray")
    assert s.images.shape == (12, 340, 512, 3) and num_lights(s.lights) == 12
    L = np.asarray(s.lights.direction)
    assert np.all(L[:, 2] < 0)
    cx, cy, r = s.meta["sphere_circle"]
    assert abs(np.pi * r * r - s.mask.sum()) < 0.01 * s.mask.sum()
    assert s.truth.normals[int(round(cy)), int(round(cx)), 2] < -0.999
    err = _angular_error_deg(_least_squares_normals(s.images, L, s.mask), s.truth.normals[s.mask])
    # an axis mix-up (y or z not flipped) gives tens of degrees; shadows and the 8-bit images
    # leave a few degrees
    assert err.mean() < 7.0, err.mean()
    flipped = L * [1, -1, 1]
    err_wrong = _angular_error_deg(_least_squares_normals(s.images, flipped, s.mask), s.truth.normals[s.mask])
    assert err_wrong.mean() > 3 * err.mean()


@pytest.mark.shared_data
def test_uw_cat_loads_and_bad_listing(tmp_path):
    s = load_uw_psm(need(UW), "cat")
    assert s.images.shape[0] == 12 and (s.truth is None or s.truth.normals is None) and s.mask.any()
    root = tmp_path / "uw"
    shutil.copytree(UW / "owl", root / "owl")
    shutil.copy(UW / "owl.txt", root / "owl.txt")
    (root / "lights.txt").write_text("\n".join((UW / "lights.txt").read_text().splitlines()[:12]) + "\n")
    with pytest.raises(DataError, match="says 12 lights but lists 11"):
        load_uw_psm(root, "owl")


# --------------------------------------------------------------------------- plain folder


def _lambert_sphere(h=32, w=32):
    v, u = np.mgrid[:h, :w]
    x, y = (u - (w - 1) / 2) / (0.4 * w), (v - (h - 1) / 2) / (0.4 * h)
    inside = x * x + y * y < 1
    n = np.stack([x, y, -np.sqrt(np.clip(1 - x * x - y * y, 0, None))], -1)
    return n, inside


def test_folder_directional_yaml(tmp_path):
    import tifffile
    import yaml

    n, inside = _lambert_sphere()
    dirs_cv = np.array([[0.3, -0.2, -1.0], [-0.4, 0.1, -1.0], [0.0, 0.5, -1.0], [0.1, 0.1, -1.0]])
    dirs_cv /= np.linalg.norm(dirs_cv, axis=1, keepdims=True)
    rgb = np.array([1.0, 0.8, 0.5])
    albedo = 0.7
    dark = 0.02
    truth = albedo * np.maximum(n @ dirs_cv.T, 0).transpose(2, 0, 1)[..., None] * rgb * inside[..., None]
    truth[0, 16, 16] = 1.5  # a saturated pixel in the first image
    lin = truth + dark
    enc = np.clip(lin, 0, 1) ** (1 / 2.2)  # gamma-encoded files
    names = []
    for k in range(4):
        name = f"img_{k}.png" if k < 3 else "img_3.tif"
        q = np.round(enc[k] * 65535).astype(np.uint16)
        write_png(tmp_path / name, q) if k < 3 else tifffile.imwrite(tmp_path / name, q)
        names.append(name)
    write_png(tmp_path / "dark.png", np.full((32, 32, 3), round(dark ** (1 / 2.2) * 65535), np.uint16))
    write_png(tmp_path / "mask.png", (inside * 255).astype(np.uint8))
    cfg = {
        "gamma": 2.2,
        "dark": "dark.png",
        "saturation": 0.999,
        "frame": "y_up",
        "camera": {"K": [[50.0, 0, 15.5], [0, 52.0, 15.0], [0, 0, 1]], "distortion": [0.01, -0.002, 0.0, 0.0]},
        "lights": [{"direction": (d * [1, -1, -1]).tolist(), "intensity": rgb.tolist()} for d in dirs_cv],
    }
    (tmp_path / "lights.yaml").write_text(yaml.safe_dump(cfg))
    s = load_folder(tmp_path)
    assert s.meta["filenames"] == names
    np.testing.assert_allclose(np.asarray(s.lights.direction), dirs_cv, atol=1e-6)
    assert not s.valid[0, 16, 16] and s.valid[1, 16, 16] and s.valid[0, 10, 10]
    ok = s.valid & inside[None]
    expect = truth / rgb
    np.testing.assert_allclose(s.images[ok], expect[ok], atol=2e-4)
    assert s.mask.sum() == inside.sum()
    assert float(s.camera.fy) == 52.0 and float(s.camera.distortion.k2) == -0.002
    assert float(s.camera.distortion.p1) == 0.0


def test_folder_point_lights_json(tmp_path):
    for k in range(2):
        write_png(tmp_path / f"{k}.png", np.full((6, 7), 1000 * (k + 1), np.uint16))
    cfg = {
        "lights": [
            {"position": [0.1, 0.0, 0.0], "intensity": 2.0, "axis": [0, 0, 2], "falloff": 3.0, "radius": 0.01},
            {"position": [-0.1, 0.0, 0.0], "attenuation": [1.0, 0.0, 1.0]},
        ]
    }
    (tmp_path / "lights.json").write_text(json.dumps(cfg))
    s = load_folder(tmp_path)
    lights = s.lights
    assert type(lights).__name__ == "SphereLight"
    np.testing.assert_allclose(np.asarray(lights.radius), [0.01, 0.0])
    np.testing.assert_allclose(np.asarray(lights.position), [[0.1, 0, 0], [-0.1, 0, 0]])
    np.testing.assert_allclose(np.asarray(lights.intensity), [2.0, 1.0])
    np.testing.assert_allclose(np.asarray(lights.falloff.exponent), [3.0, 0.0])
    np.testing.assert_allclose(np.asarray(lights.falloff.axis[0]), [0, 0, 1])
    np.testing.assert_allclose(np.asarray(lights.attenuation[1]), [1, 0, 1])
    np.testing.assert_allclose(s.meta["light_radii"], [0.01, 0.0])
    assert s.mask.all() and s.camera.orthographic
    np.testing.assert_allclose(s.images[1], 2000 / 65535, rtol=1e-6)


@pytest.mark.parametrize(
    "cfg, error",
    [
        ({"lights": [{"direction": [0, 0, -1]}]}, "1 lights but there are 2 images"),
        ({"lights": [{"direction": [0, 0, -1]}, {"position": [0, 0, 0]}]}, "exactly one of"),
        ({"lights": [{"direction": [0, 0, -1]}, {"direction": [0, 0, -1], "colour": 1}]}, "unknown keys"),
        ({"lights": [{"direction": [0, 0, -1]}, {"direction": [0, 0]}]}, "3 finite numbers"),
        ({"lights": [{"direction": [0, 0, -1]}, {"direction": [0, 0, -1], "intensity": -1}]}, "> 0"),
        ({"frame": "z_up", "lights": [{"direction": [0, 0, -1]}] * 2}, "frame"),
        ({"mask": "m.png", "lights": [{"direction": [0, 0, -1]}] * 2}, "m.png"),
        ({"lights": "none"}, "non-empty list"),
    ],
)
def test_folder_bad_light_file(tmp_path, cfg, error):
    for k in range(2):
        write_png(tmp_path / f"{k}.png", np.full((6, 7), 1000, np.uint16))
    (tmp_path / "lights.json").write_text(json.dumps(cfg))
    before = _snapshot(tmp_path)
    with pytest.raises(DataError, match=error):
        load_folder(tmp_path)
    assert _snapshot(tmp_path) == before


def test_folder_nan_and_non_unit(tmp_path):
    import tifffile

    a = np.linspace(0.2, 0.8, 42, dtype=np.float32).reshape(6, 7)  # shading: a flat stack is refused
    tifffile.imwrite(tmp_path / "0.tif", a)
    b = a.copy()
    b[2, 3] = np.nan
    tifffile.imwrite(tmp_path / "1.tif", b)
    (tmp_path / "lights.json").write_text(json.dumps({"lights": [{"direction": [0, 0, -2]}] * 2}))
    with pytest.warns(UserWarning, match="not unit length"), pytest.raises(DataError, match="1.tif contains 1 NaN"):
        load_folder(tmp_path)
    tifffile.imwrite(tmp_path / "1.tif", a)
    with pytest.warns(UserWarning, match="not unit length"):
        s = load_folder(tmp_path)
    np.testing.assert_allclose(np.asarray(s.lights.direction), [[0, 0, -1]] * 2)
    with pytest.raises(DataError, match="no light file"):
        (tmp_path / "empty").mkdir()
        load_folder(tmp_path / "empty")


# --------------------------------------------------------------------------- camera response from the config


def _data_cfg(**data):
    from sfs_jax.config import config_from_dict

    return config_from_dict({"data": data})


def test_diligent_config_gamma_and_raw_saturation(tmp_path):
    """data.gamma undoes the response (the intensities are in pixel units: (c / E)^g), and
    data.saturation is decided on the raw values: a blue value at full scale is saturated although
    dividing it by its intensity 4 and linearising takes it far below the threshold."""
    from sfs_jax.io.load import load_scene

    f = _mini_diligent(tmp_path / "obj")
    q = np.asarray(read_image(f / "002.png", as_float=False)).copy()
    q[3, 4, 2] = 65535
    write_png(f / "002.png", q)
    raw = read_image(f / "002.png")
    E = np.array([1.0, 2.0, 4.0])
    s = load_scene(_data_cfg(format="diligent", path=str(f), gamma=0.9, saturation=0.999))
    np.testing.assert_allclose(s.images[1], (raw / E) ** 0.9, rtol=1e-5)
    assert s.images[1, 3, 4, 2] < 0.5 and not s.valid[1, 3, 4] and s.valid.sum() == s.valid.size - 1
    assert s.meta["gamma"] == 0.9
    plain = load_scene(_data_cfg(format="diligent", path=str(f)))
    assert plain.valid is None
    np.testing.assert_allclose(plain.images[1], raw / E, rtol=1e-6)
    srgb = load_scene(_data_cfg(format="diligent", path=str(f), gamma="srgb"))
    np.testing.assert_allclose(srgb.images[1], srgb_to_linear(raw) / E, rtol=1e-5)


def _grey_folder(folder: Path, light_file: dict | None = None):
    import yaml

    folder.mkdir(parents=True, exist_ok=True)
    for k in range(2):
        write_png(folder / f"{k}.png", np.full((6, 7), 20000 * (k + 1), np.uint16))
    (folder / "lights.yaml").write_text(
        yaml.safe_dump({"lights": [{"direction": [0, 0, -1]}] * 2, **(light_file or {})})
    )
    return folder


def test_folder_config_response_and_light_file_response(tmp_path):
    """The config's data.gamma/data.response is used where the light file gives none; both given
    must agree, else a DataError naming both."""
    from sfs_jax.io.load import load_scene

    f = _grey_folder(tmp_path / "a")
    c = np.array([20000, 40000]) / 65535
    s = load_scene(_data_cfg(format="folder", path=str(f), gamma=2.2))
    np.testing.assert_allclose(s.images[:, 0, 0], c**2.2, rtol=1e-5)
    # a response table, found relative to data.path
    np.savetxt(f / "inv.txt", np.linspace(0, 1, 1001) ** 2)
    s = load_scene(_data_cfg(format="folder", path=str(f), response="inv.txt"))
    np.testing.assert_allclose(s.images[:, 0, 0], c**2, rtol=1e-3)
    # the light file's gamma alone, and the same value in both
    g = _grey_folder(tmp_path / "b", {"gamma": 2.2})
    np.testing.assert_allclose(load_scene(_data_cfg(format="folder", path=str(g))).images[:, 0, 0], c**2.2, rtol=1e-5)
    np.testing.assert_allclose(
        load_scene(_data_cfg(format="folder", path=str(g), gamma=2.2)).images[:, 0, 0], c**2.2, rtol=1e-5
    )
    with pytest.raises(DataError, match=r"data.gamma 1.8 in the config disagrees with gamma 2.2 in .*lights.yaml"):
        load_scene(_data_cfg(format="folder", path=str(g), gamma=1.8))
    with pytest.raises(DataError, match="data.response .*disagrees with gamma 2.2"):
        np.savetxt(g / "inv.txt", np.linspace(0, 1, 11) ** 2)
        load_scene(_data_cfg(format="folder", path=str(g), response="inv.txt"))
    # config and light file both name the same table: fine
    h = _grey_folder(tmp_path / "c", {"response": "inv.txt"})
    np.savetxt(h / "inv.txt", np.linspace(0, 1, 1001) ** 2)
    s = load_scene(_data_cfg(format="folder", path=str(h), response=str(h / "inv.txt")))
    np.testing.assert_allclose(s.images[:, 0, 0], c**2, rtol=1e-3)


def test_config_response_table_errors(tmp_path):
    from sfs_jax.io.load import load_scene

    f = _grey_folder(tmp_path / "a")
    with pytest.raises(DataError, match="data.response 'nope.txt' not found"):
        load_scene(_data_cfg(format="folder", path=str(f), response="nope.txt"))
    np.savetxt(f / "bad.txt", [0.0, 0.5, 0.4, 1.0])
    with pytest.raises(DataError, match="bad.txt must hold N >= 2 finite, increasing"):
        load_scene(_data_cfg(format="folder", path=str(f), response="bad.txt"))
    (f / "text.txt").write_text("zero\none\n")
    with pytest.raises(DataError, match="text.txt is not a numeric table"):
        load_scene(_data_cfg(format="folder", path=str(f), response="text.txt"))


@pytest.mark.shared_data
def test_uw_and_mitsuba_loaders_apply_config_gamma():
    from sfs_jax.io.load import load_scene

    need(UW)
    plain = load_scene(_data_cfg(format="uw_psm", path=str(UW), object="gray"))
    s = load_scene(_data_cfg(format="uw_psm", path=str(UW), object="gray", gamma=1.112, saturation=0.5))
    np.testing.assert_allclose(s.images, plain.images**1.112, rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(~s.valid, np.any(plain.images >= 0.5, axis=-1))  # any channel
    assert (~s.valid).any() and s.valid.any()
    path = need(DATA / "mitsuba_dev" / "sphere_point_diffuse")
    plain = load_scene(_data_cfg(format="mitsuba", path=str(path)))
    s = load_scene(_data_cfg(format="mitsuba", path=str(path), gamma=2.0, saturation=0.2))
    np.testing.assert_allclose(s.images, plain.images**2.0, rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(s.valid, plain.valid & (plain.images < 0.2))
