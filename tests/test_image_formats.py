"""Image formats (sfs_jax.io.formats): each written by a writer other than the reader under test
(pypng, a hand-written TIFF, Pillow, a hand-written Radiance RGBE file, OpenEXR's writer, a DNG
written by tifffile for LibRaw), read back exactly; truncated files and missing extras give one
DataError line; a folder capture fits the same in every format."""

from __future__ import annotations

import struct
import sys
import time
from pathlib import Path

import numpy as np
import OpenEXR
import png
import pytest
import tifffile
import yaml
from PIL import Image

from sfs_jax.apps.cli import main
from sfs_jax.config import config_from_dict
from sfs_jax.fitting import fit_scene
from sfs_jax.fitting.metrics import angular_error_deg
from sfs_jax.io.images import read_image
from sfs_jax.io.load import load_scene
from sfs_jax.scene import DataError
from sfs_jax.synthetic import make_scene

# --------------------------------------------------------------------------- independent writers


def write_png(path, a):
    """An 8- or 16-bit PNG (H, W[, 1..4]) by pypng."""
    planes = 1 if a.ndim == 2 else a.shape[2]
    w = png.Writer(a.shape[1], a.shape[0], greyscale=planes <= 2, alpha=planes in (2, 4), bitdepth=8 * a.dtype.itemsize)
    with open(path, "wb") as f:
        w.write(f, a.reshape(a.shape[0], -1).tolist())


def write_tiff(path, a):
    """A baseline little-endian uncompressed TIFF, one strip, by hand: uint8/uint16/float32, grey or RGB."""
    h, w = a.shape[:2]
    spp = 1 if a.ndim == 2 else a.shape[2]
    bits = 8 * a.dtype.itemsize
    data = np.ascontiguousarray(a, a.dtype.newbyteorder("<")).tobytes()
    n_tags = 11
    bits_at = 8 + 2 + 12 * n_tags + 4  # the BitsPerSample array, after the IFD
    data_at = bits_at + 2 * spp

    def short(code, value):
        return struct.pack("<HHIHH", code, 3, 1, value, 0)

    def long(code, value):
        return struct.pack("<HHII", code, 4, 1, value)

    tags = [
        long(256, w),
        long(257, h),
        short(258, bits) if spp == 1 else struct.pack("<HHII", 258, 3, spp, bits_at),
        short(259, 1),  # no compression
        short(262, 1 if spp == 1 else 2),  # BlackIsZero or RGB
        long(273, data_at),  # strip offset
        short(277, spp),
        long(278, h),  # rows per strip
        long(279, len(data)),
        short(284, 1),  # chunky (interleaved) samples
        short(339, 3 if a.dtype.kind == "f" else 1),  # sample format: IEEE float or unsigned
    ]
    assert len(tags) == n_tags
    head = b"II*\x00" + struct.pack("<IH", 8, n_tags) + b"".join(tags) + struct.pack("<I", 0)
    Path(path).write_bytes(head + struct.pack("<" + "H" * spp, *[bits] * spp) + data)


def rgbe_encode(rgb):
    """Ward's float → RGBE: shared exponent e of the largest channel, 8-bit mantissas (floored)."""
    rgb = np.asarray(rgb, np.float64)
    v = rgb.max(axis=-1)
    mant, e = np.frexp(v)
    scale = np.where(v > 1e-32, mant * 256.0 / np.where(v > 0, v, 1.0), 0.0)
    out = np.zeros(rgb.shape[:-1] + (4,), np.uint8)
    out[..., :3] = np.floor(rgb * scale[..., None])
    out[..., 3] = np.where(v > 1e-32, e + 128, 0)
    return out


def rgbe_decode_reference(rgbe):
    """RGBE → float as Radiance's ``colr_color`` reads it: (m + ½) · 2^(e − 136), 0 where e = 0."""
    e = rgbe[..., 3].astype(np.int64)
    f = np.where(e > 0, np.ldexp(1.0, e - 136), 0.0)
    return (rgbe[..., :3] + 0.5) * f[..., None]


def write_hdr(path, rgb):
    """A Radiance HDR file in the flat (uncompressed) RGBE variant, by hand."""
    h, w = rgb.shape[:2]
    head = f"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y {h} +X {w}\n".encode()
    Path(path).write_bytes(head + rgbe_encode(rgb).tobytes())


def write_exr(path, channels: dict):
    """An OpenEXR file by OpenEXR's own writer (ZIP compression, scanlines)."""
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    channels = {k: np.ascontiguousarray(v) for k, v in channels.items()}  # the writer ignores strides
    with OpenEXR.File(header, channels) as f:
        f.write(str(path))


DNG_BLACK, DNG_WHITE = 256, 4095


def write_dng(path, level, h=32, w=48):
    """A DNG of a flat grey field (every photosite at ``level`` of black..white), RGGB, by tifffile."""
    cfa = np.full((h, w), round(DNG_BLACK + level * (DNG_WHITE - DNG_BLACK)), np.uint16)
    one = (1, 1)
    tags = [
        (50706, "B", 4, (1, 4, 0, 0), True),  # DNGVersion
        (50708, "s", 0, "sfs_jax test", True),  # UniqueCameraModel
        (33421, "H", 2, (2, 2), True),  # CFARepeatPatternDim
        (33422, "B", 4, (0, 1, 1, 2), True),  # CFAPattern: RGGB
        (50714, "H", 1, (DNG_BLACK,), True),  # BlackLevel
        (50717, "H", 1, (DNG_WHITE,), True),  # WhiteLevel
        (50721, "2i", 9, (1, 1, 0, 1, 0, 1, 0, 1, 1, 1, 0, 1, 0, 1, 0, 1, 1, 1), True),  # ColorMatrix1
        (50728, "2I", 3, one * 3, True),  # AsShotNeutral: white balance 1, 1, 1
        (50778, "H", 1, (21,), True),  # CalibrationIlluminant1: D65
    ]
    tifffile.imwrite(path, cfa, photometric=32803, extratags=tags, subfiletype=0)
    return (cfa[0, 0] - DNG_BLACK) / (DNG_WHITE - DNG_BLACK)


# --------------------------------------------------------------------------- exact reads


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("planes", [1, 2, 3, 4])
def test_png_read_exactly(tmp_path, dtype, planes):
    rng = np.random.default_rng(planes)
    shape = (13, 17) if planes == 1 else (13, 17, planes)
    a = rng.integers(0, np.iinfo(dtype).max + 1, shape, dtype=dtype)
    write_png(tmp_path / "a.png", a)
    colour = a if planes == 1 else a[..., 0] if planes == 2 else a[..., :3]  # alpha dropped
    got = read_image(tmp_path / "a.png", as_float=False)
    assert got.dtype == dtype
    np.testing.assert_array_equal(got, colour)
    f = read_image(tmp_path / "a.png")
    assert f.dtype == np.float32
    np.testing.assert_array_equal(f, (colour / np.iinfo(dtype).max).astype(np.float32))


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32])
@pytest.mark.parametrize("planes", [1, 3])
def test_tiff_read_exactly(tmp_path, dtype, planes):
    rng = np.random.default_rng(7)
    shape = (11, 9) if planes == 1 else (11, 9, 3)
    if dtype == np.float32:
        a = (rng.random(shape) * 5.0).astype(np.float32)  # linear radiance, above 1 too
    else:
        a = rng.integers(0, np.iinfo(dtype).max + 1, shape, dtype=dtype)
    write_tiff(tmp_path / "a.tif", a)
    got = read_image(tmp_path / "a.tif", as_float=False)
    assert got.dtype == dtype
    np.testing.assert_array_equal(got, a)
    unit = a if dtype == np.float32 else (a / np.iinfo(dtype).max).astype(np.float32)
    np.testing.assert_array_equal(read_image(tmp_path / "a.tif"), unit)  # floats not divided


@pytest.mark.parametrize("dtype", [np.uint16, np.float32])
def test_pillow_compressed_tiff_read_exactly(tmp_path, dtype):
    rng = np.random.default_rng(8)
    a = (rng.random((20, 14)) * 3).astype(np.float32) if dtype == np.float32 else rng.integers(0, 65536, (20, 14))
    a = a.astype(dtype)
    Image.fromarray(a).save(tmp_path / "p.tiff", compression="tiff_adobe_deflate")
    np.testing.assert_array_equal(read_image(tmp_path / "p.tiff", as_float=False), a)


def test_hdr_read_within_rgbe_quantisation(tmp_path):
    rng = np.random.default_rng(3)
    rgb = np.exp(rng.uniform(np.log(1e-3), np.log(50.0), (40, 50, 3)))  # linear radiance, 4.7 decades
    rgb[0, 0] = 0.0
    write_hdr(tmp_path / "a.hdr", rgb)
    got = read_image(tmp_path / "a.hdr")
    assert got.dtype == np.float32 and got.shape == rgb.shape
    # exactly Radiance's reading of the stored bytes ...
    np.testing.assert_array_equal(got, rgbe_decode_reference(rgbe_encode(rgb)).astype(np.float32))
    # ... the centre of the mantissa step 2^(e-8) the radiance written falls in: within half a step
    half_step = np.ldexp(1.0, np.frexp(rgb.max(axis=-1))[1] - 9)[..., None]
    err = np.abs(got.astype(np.float64) - rgb)
    assert np.all(err <= half_step * (1 + 1e-6))
    largest = rgb.argmax(axis=-1)[..., None]  # its mantissa (≥ 128) spans the step evenly: no bias
    bias = np.mean(np.take_along_axis((got - rgb) / half_step, largest, -1)[1:])
    assert abs(bias) < 0.1, f"mean error of the largest channel {bias:.3f} half steps"  # floor's bias: -1
    assert got[0, 0].tolist() == [0.0, 0.0, 0.0]
    np.testing.assert_array_equal(read_image(tmp_path / "a.hdr", as_float=False), got)  # float: no scaling


def test_exr_read_exactly(tmp_path):
    rng = np.random.default_rng(5)
    rgb = (rng.random((9, 7, 3)) * 8).astype(np.float32)
    write_exr(tmp_path / "f.exr", {"RGB": rgb})
    got = read_image(tmp_path / "f.exr")
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got, rgb)  # linear: not divided by anything
    half = rgb.astype(np.float16)
    write_exr(tmp_path / "h.exr", {"R": half[..., 0], "G": half[..., 1], "B": half[..., 2], "A": half[..., 0]})
    np.testing.assert_array_equal(read_image(tmp_path / "h.exr"), half.astype(np.float32))
    write_exr(tmp_path / "y.exr", {"Y": half[..., 1]})
    np.testing.assert_array_equal(read_image(tmp_path / "y.exr"), half[..., 1].astype(np.float32))
    write_exr(tmp_path / "z.exr", {"Z": rgb[..., 0], "N": rgb[..., 1]})
    with pytest.raises(DataError, match="z.exr has channels"):
        read_image(tmp_path / "z.exr")


def test_raw_dng_is_linear_with_black_and_white_levels(tmp_path):
    for level in (0.1, 0.4, 0.8, 0.95):
        expect = write_dng(tmp_path / "a.dng", level)
        got = read_image(tmp_path / "a.dng")
        assert got.shape == (32, 48, 3)
        # black level subtracted, white level → 1, no per-image rescaling of bright images
        np.testing.assert_allclose(got, expect, atol=1.5 / 65535)


def test_expect_16bit_quiet_for_16_bits_and_warns_for_8(tmp_path, recwarn):
    write_png(tmp_path / "a.png", np.full((4, 4, 3), 300, np.uint16))
    read_image(tmp_path / "a.png", expect_16bit=True)
    assert not [w for w in recwarn if "bits were expected" in str(w.message)]
    write_tiff(tmp_path / "b.tif", np.full((4, 4), 7, np.uint8))
    with pytest.warns(UserWarning, match="8-bit TIF where 16 bits"):
        read_image(tmp_path / "b.tif", expect_16bit=True)


# --------------------------------------------------------------------------- broken files


def _c16(shape=(40, 30, 3)):
    return np.random.default_rng(9).integers(0, 65536, shape, dtype=np.uint16)


WRITERS = {
    "a16.png": lambda p: write_png(p, _c16()),
    "a8.png": lambda p: write_png(p, (_c16() >> 8).astype(np.uint8)),
    "a.tif": lambda p: write_tiff(p, _c16()),
    "deflate.tiff": lambda p: Image.fromarray(_c16()[..., 0]).save(p, compression="tiff_adobe_deflate"),
    "a.hdr": lambda p: write_hdr(p, _c16() / 1000.0),
    "a.exr": lambda p: write_exr(p, {"RGB": (_c16() / 1000.0).astype(np.float32)}),
    "a.dng": lambda p: write_dng(p, 0.5),
}


@pytest.mark.parametrize("name", WRITERS)
def test_truncated_file_is_one_data_error_line_naming_it(tmp_path, name, capfd):
    path = tmp_path / name
    WRITERS[name](path)
    read_image(path)  # whole: reads
    cut = tmp_path / f"cut_{name}"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    capfd.readouterr()
    with pytest.raises(DataError, match=f"{cut.name}: the file is truncated or corrupt") as e:
        read_image(cut)
    assert "\n" not in str(e.value)
    assert capfd.readouterr().err == ""  # the C libraries' own messages are held: one line is all


def test_a_decode_that_succeeds_passes_the_librarys_messages_on(capfd):
    import os

    from sfs_jax.io.formats import native_stderr_held

    with native_stderr_held():
        os.write(2, b"libfoo: a warning\n")
    assert capfd.readouterr().err == "libfoo: a warning\n"
    with pytest.raises(RuntimeError), native_stderr_held():
        os.write(2, b"libfoo: cannot decode\n")
        raise RuntimeError("corrupt")
    assert capfd.readouterr().err == ""


def test_cli_names_a_truncated_image_in_one_line(tmp_path, capsys):
    folder = tmp_path / "capture"
    folder.mkdir()
    for k in range(2):
        write_png(folder / f"{k}.png", _c16((8, 9)))
    (folder / "1.png").write_bytes((folder / "1.png").read_bytes()[:100])
    (folder / "lights.yaml").write_text(yaml.safe_dump({"lights": [{"direction": [0, 0, -1]}] * 2}))
    (tmp_path / "fit.yaml").write_text(yaml.safe_dump({"data": {"format": "folder", "path": str(folder)}}))
    assert main(["fit", str(tmp_path / "fit.yaml"), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "1.png: the file is truncated or corrupt" in err
    assert not (tmp_path / "run").exists()


def test_corrupt_png_data_raises_data_error(tmp_path):
    write_png(tmp_path / "a.png", np.arange(600, dtype=np.uint16).reshape(20, 30))
    data = bytearray((tmp_path / "a.png").read_bytes())
    data[len(data) // 2] ^= 0xFF  # a flipped byte in the image data: bad CRC
    (tmp_path / "bad.png").write_bytes(bytes(data))
    with pytest.raises(DataError, match="bad.png: the file is truncated or corrupt"):
        read_image(tmp_path / "bad.png")


@pytest.mark.parametrize("module, extra, name", [("OpenEXR", "exr", "a.exr"), ("rawpy", "raw", "a.dng")])
def test_missing_extra_is_one_line_naming_it(tmp_path, monkeypatch, module, extra, name):
    write_exr(tmp_path / "a.exr", {"Y": np.ones((4, 4), np.float32)})
    write_dng(tmp_path / "a.dng", 0.5)
    monkeypatch.setitem(sys.modules, module, None)  # `import module` now raises ImportError
    with pytest.raises(DataError) as e:
        read_image(tmp_path / name)
    msg = str(e.value)
    assert "\n" not in msg and name in msg and f"pip install 'sfs_jax[{extra}]'" in msg


# --------------------------------------------------------------------------- acceptance: same fit in every format

FORMATS = ("png16", "tiff16", "tiff_float", "exr", "hdr")


def _save(path: Path, fmt: str, img: np.ndarray) -> str:
    """One image (H, W, 3) in [0, 1] in format ``fmt``; returns the file name."""
    q16 = np.round(img * 65535).astype(np.uint16)
    if fmt == "png16":
        write_png(path.with_suffix(".png"), q16)
        return path.with_suffix(".png").name
    if fmt == "tiff16":
        write_tiff(path.with_suffix(".tif"), q16)
        return path.with_suffix(".tif").name
    if fmt == "tiff_float":
        write_tiff(path.with_suffix(".tiff"), img.astype(np.float32))
        return path.with_suffix(".tiff").name
    if fmt == "exr":
        write_exr(path.with_suffix(".exr"), {"RGB": img.astype(np.float32)})
        return path.with_suffix(".exr").name
    write_hdr(path.with_suffix(".hdr"), img)
    return path.with_suffix(".hdr").name


def synthetic_capture():
    """A small RGB point-light scene (its images scaled into [0, 1], the lights with them)."""
    scene = make_scene(size=24, num_lights=6, channels=3, seed=0)
    scale = 1.0 / (1.05 * float(scene.images.max()))
    lights = scene.lights
    entries = [
        {"position": p.tolist(), "intensity": float(i) * scale, "attenuation": a.tolist()}
        for p, i, a in zip(np.asarray(lights.position), np.asarray(lights.intensity), np.asarray(lights.attenuation))
    ]
    cam = scene.camera
    light_file = {
        "camera": {"model": "pinhole", **{k: float(getattr(cam, k)) for k in ("fx", "fy", "cx", "cy")}},
        "lights": entries,
    }
    return scene, np.asarray(scene.images, np.float64) * scale, light_file


def _fit_folder(folder: Path):
    cfg = config_from_dict(  # clean images: the L2 stage alone
        {"data": {"format": "folder", "path": str(folder)}, "fit": {"max_steps": 15}, "loss": {"data": "l2"}}
    )
    return fit_scene(load_scene(cfg), cfg, log=None)


@pytest.mark.slow  # one cold compile of the fit: 130-190 s on a loaded 2-core machine, ~25 s warm
def test_folder_capture_fits_the_same_in_every_format(tmp_path):
    scene, images, light_file = synthetic_capture()
    fits, load_s = {}, {}
    for fmt in FORMATS:
        folder = tmp_path / fmt
        folder.mkdir()
        write_png(folder / "mask.png", scene.mask.astype(np.uint8) * 255)
        names = [_save(folder / f"img_{k:02d}", fmt, im) for k, im in enumerate(images)]
        (folder / "lights.yaml").write_text(yaml.safe_dump({**light_file, "images": names}))
        t0 = time.perf_counter()
        loaded = load_scene(config_from_dict({"data": {"format": "folder", "path": str(folder)}}))
        load_s[fmt] = time.perf_counter() - t0
        # 16 bit: half a step of 1/65535; float: exact; RGBE: half a mantissa step, 2^-9 below 1
        np.testing.assert_allclose(loaded.images, images, rtol=0, atol={"hdr": 2**-9}.get(fmt, 0.5 / 65535 + 1e-7))
        fits[fmt] = _fit_folder(folder)
    mask = scene.mask
    ref = fits["png16"].normals
    truth_err = float(np.mean(angular_error_deg(ref, scene.truth.normals, mask)))
    assert truth_err < 3.0, f"the 16-bit PNG fit is {truth_err:.2f}° from the truth"
    apart = {fmt: float(np.mean(angular_error_deg(fits[fmt].normals, ref, mask))) for fmt in FORMATS}
    print(f"\nmean angle to the 16-bit PNG fit (°): {apart}; PNG fit vs truth {truth_err:.3f}°; load s {load_s}")
    # the same integers, and the same floats, are the same fit
    np.testing.assert_array_equal(fits["tiff16"].normals, fits["png16"].normals)
    np.testing.assert_array_equal(fits["exr"].normals, fits["tiff_float"].normals)
    for fmt, deg in apart.items():
        assert deg < 0.05, f"{fmt}: the fit is {deg:.3f}° (mean) from the 16-bit PNG fit"
