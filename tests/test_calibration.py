"""Sphere fitting, mirror-ball light directions and diffuse-reference intensities."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sfs_jax.calibration import (
    fit_circle,
    fit_circle_to_mask,
    highlight_centroids,
    light_directions_from_chrome_sphere,
    light_intensities_from_reference,
    reflect_view,
    response_exponent_from_reference,
    sphere_normals,
    sphere_normals_from_mask,
)
from sfs_jax.config import DEMO_CONFIG
from sfs_jax.scene import DataError

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
UW = DATA / "uw_psm"


def disc(h, w, cx, cy, r):
    v, u = np.mgrid[:h, :w]
    return (u - cx) ** 2 + (v - cy) ** 2 < r * r


def angles_deg(a, b):
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1, 1)))


def test_fit_circle_exact_points():
    t = np.linspace(0, 2 * np.pi, 50, endpoint=False)
    pts = np.stack([3.5 + 7.25 * np.cos(t), -2.0 + 7.25 * np.sin(t)], -1)
    np.testing.assert_allclose(fit_circle(pts), (3.5, -2.0, 7.25), atol=1e-10)


def test_fit_circle_to_rasterised_disc():
    cx, cy, r = fit_circle_to_mask(disc(80, 100, 47.3, 38.6, 25.4))
    assert abs(cx - 47.3) < 0.1 and abs(cy - 38.6) < 0.1 and abs(r - 25.4) < 0.15


def test_sphere_normals_from_mask_frame():
    m = disc(64, 64, 31.5, 31.5, 20.0)
    n = sphere_normals_from_mask(m)
    np.testing.assert_allclose(np.linalg.norm(n[m], axis=-1), 1.0, atol=1e-9)
    assert np.all(n[~m] == 0)
    assert n[32, 32, 2] < -0.99  # centre faces the camera (OpenCV: -z)
    assert n[31, 50, 0] > 0.8 and n[14, 31, 1] < -0.8  # right of centre: +x; above: -y
    with pytest.raises(DataError, match="too few"):
        sphere_normals_from_mask(np.zeros((10, 10), bool))


def test_reflect_view_is_mirror_reflection():
    v = np.array([0.0, 0.0, -1.0])
    n = np.array([0.3, -0.2, -1.0])
    n /= np.linalg.norm(n)
    l = reflect_view(n, v)
    np.testing.assert_allclose(np.linalg.norm(l), 1.0, atol=1e-12)
    h = (l + v) / np.linalg.norm(l + v)
    np.testing.assert_allclose(h, n, atol=1e-12)  # n bisects view and light
    assert angles_deg(l, n) == pytest.approx(angles_deg(v, n))


def _synthetic_chrome(dirs, h=96, w=128, cx=60.3, cy=47.8, r=36.0, spot=3.0):
    """A mirror ball lit by small distant sources: a saturated blob (~70 pixels, like the UW
    images) centred where n bisects v and l."""
    v, u = np.mgrid[:h, :w]
    mask = disc(h, w, cx, cy, r)
    imgs = []
    for l in dirs:
        hvec = l + np.array([0, 0, -1.0])
        hvec /= np.linalg.norm(hvec)
        pu, pv = cx + r * hvec[0], cy + r * hvec[1]
        blob = np.exp(-((u - pu) ** 2 + (v - pv) ** 2) / (2 * spot**2))
        imgs.append(np.minimum(3.0 * blob, 1.0) * mask)
    return np.stack(imgs), mask


def test_chrome_calibration_synthetic():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(8, 3)) * [0.4, 0.4, 0.1]
    d[:, 2] = -1
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    imgs, mask = _synthetic_chrome(d)
    est = light_directions_from_chrome_sphere(imgs, mask)
    err = angles_deg(est, d)
    assert err.max() < 1.0, err
    # the usual mistake, taking the sphere normal at the highlight as the light, is far off
    cx, cy, r = fit_circle_to_mask(mask)
    uv = highlight_centroids(imgs, mask)
    naive = sphere_normals(uv[:, 0], uv[:, 1], cx, cy, r)
    assert angles_deg(naive, d).mean() > 5 * err.mean()


def test_intensities_from_reference_synthetic():
    m = disc(64, 64, 31.5, 31.5, 25.0)
    n = sphere_normals_from_mask(m)
    d = np.array([[0.3, -0.2, -1.0], [-0.5, 0.1, -1.0], [0.0, 0.6, -1.0]])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    E = np.array([[1.0, 0.9, 0.8], [0.5, 0.6, 0.7], [2.0, 1.5, 1.0]]) * 0.4
    imgs = np.maximum(np.einsum("hwc,kc->khw", n, d), 0)[..., None] * E[:, None, None, :] * m[None, :, :, None]
    np.testing.assert_allclose(light_intensities_from_reference(imgs, n, m, d), E, rtol=1e-9)
    grey = imgs.mean(-1)
    np.testing.assert_allclose(light_intensities_from_reference(grey, n, m, d), E.mean(1), rtol=1e-9)
    with pytest.raises(DataError, match="dirs"):
        light_intensities_from_reference(grey, n, m, d[:2])


@pytest.mark.shared_data
def test_chrome_calibration_against_uw_lights():
    """UW ``chrome`` against the course's ``lights.txt`` (calibrated from the same images by the
    course's own code): a few degrees; the normal-as-light mistake gives several times more."""
    if not UW.exists():
        pytest.skip("../shared/data not found (CI places it beside the clone)")
    from sfs_jax.io.uw_psm import load_uw_psm

    c = load_uw_psm(UW, "chrome")
    ref = np.asarray(c.lights.direction)
    est = light_directions_from_chrome_sphere(c.images, c.mask)
    err = angles_deg(est, ref)
    assert err.mean() < 4.0 and err.max() < 10.0, err
    cx, cy, r = fit_circle_to_mask(c.mask)
    uv = highlight_centroids(c.images, c.mask)
    naive = angles_deg(sphere_normals(uv[:, 0], uv[:, 1], cx, cy, r), ref)
    assert naive.mean() > 3 * err.mean()
    # relative intensities from the grey sphere: the course's lights are close to equal
    g = load_uw_psm(UW, "gray")
    E = light_intensities_from_reference(g.images.mean(-1), g.truth.normals, g.mask, np.asarray(g.lights.direction))
    assert E.shape == (12,) and np.all(E > 0) and E.std() / E.mean() < 0.05


# --------------------------------------------------------------------------- camera-response exponent


@pytest.fixture(scope="module")
def lambert_sphere():
    """A Lambert sphere rendered by sfs_jax.synthetic (orthographic, 8 directional lights, 96²)."""
    from sfs_jax.model.camera import OrthographicCamera
    from sfs_jax.synthetic import make_scene

    size = 96
    cam = OrthographicCamera(2.0 / size, (size - 1) / 2.0, (size - 1) / 2.0)
    s = make_scene(scene="sphere", size=size, num_lights=8, light_type="directional", camera=cam, dtype=np.float64)
    return s, np.asarray(s.lights.direction)


@pytest.mark.parametrize("gamma", [0.885, 1.0, 1.112, 2.2])
def test_response_exponent_recovered_from_rendered_sphere(lambert_sphere, gamma):
    """Encode the linear render as the files would (c = (E_k I)^(1/g), 16 bit, each light its own
    intensity): the exponent comes back to 0.3 % from the mask's circle alone, and the
    per-light intensities are the eliminated scales."""
    s, dirs = lambert_sphere
    E = np.linspace(0.6, 1.3, len(dirs))[:, None, None]
    lin = s.images / s.images.max() * 0.9 * E / E.max()
    enc = np.round(np.clip(lin, 0, 1) ** (1 / gamma) * 65535) / 65535
    cal = response_exponent_from_reference(enc, s.mask, dirs)
    assert abs(cal.gamma / gamma - 1) < 3e-3, cal.gamma
    A = cal.intensities
    assert A.shape == (len(dirs),)
    np.testing.assert_allclose(A / A.mean(), (E.ravel() ** (1 / gamma)) / (E.ravel() ** (1 / gamma)).mean(), rtol=3e-3)
    if gamma != 1.0:
        assert cal.rms < 0.1 * cal.rms_linear
    assert cal.stable() and abs(cal.gamma_check / gamma - 1) < 5e-3, cal.gamma_check
    # colour, 8 bit, a scale per channel: one exponent for all channels and one per channel
    rgb = np.round(np.clip(lin[..., None] * [1.0, 0.8, 0.6], 0, 1) ** (1 / gamma) * 255) / 255
    cal = response_exponent_from_reference(rgb, s.mask, dirs)
    assert abs(cal.gamma / gamma - 1) < 5e-3 and cal.intensities.shape == (len(dirs), 3)
    assert all(abs(g / gamma - 1) < 1e-2 for g in cal.per_channel), cal.per_channel


def test_response_exponent_ignores_highlights_and_saturation(lambert_sphere):
    """Bright outliers (a highlight-like spot per image) and clipped values are dropped, not fitted."""
    s, dirs = lambert_sphere
    lin = s.images / s.images.max() * 0.95
    enc = np.clip(lin, 0, 1) ** (1 / 0.9)
    v, u = np.mgrid[:96, :96]
    spot = (u - 40) ** 2 + (v - 50) ** 2 < 16
    enc = np.where(spot[None], np.minimum(enc + 0.3, 1.0), enc)
    enc = np.minimum(enc * 1.1, 1.0)  # a brighter exposure: the brightest values clip at 1
    assert (enc[:, s.mask] >= 1.0).any()
    cal = response_exponent_from_reference(enc, s.mask, dirs)
    assert abs(cal.gamma / 0.9 - 1) < 5e-3, cal.gamma
    naive = response_exponent_from_reference(enc, s.mask, dirs, saturation=None, rounds=1)
    assert abs(naive.gamma / 0.9 - 1) > abs(cal.gamma / 0.9 - 1)


def test_response_exponent_bad_input(lambert_sphere):
    s, dirs = lambert_sphere
    with pytest.raises(DataError, match="dirs must be"):
        response_exponent_from_reference(s.images, s.mask, dirs[:3])
    with pytest.raises(DataError, match="differ in size"):
        response_exponent_from_reference(s.images, s.mask[:-1], dirs)
    with pytest.raises(DataError, match="lit .* and unsaturated"):
        response_exponent_from_reference(s.images, s.mask, -dirs)  # lights behind the sphere
    with pytest.raises(DataError, match="valid must be"):
        response_exponent_from_reference(s.images, s.mask, dirs, valid=s.mask)


def _sphere_folder(folder: Path, gamma: float):
    """A folder-format capture of a matte sphere: gamma-encoded 16-bit PNGs, mask, light file."""
    import yaml
    from test_io_loaders import write_png

    folder.mkdir(parents=True)
    m = disc(80, 90, 44.5, 39.5, 30.0)
    n = sphere_normals_from_mask(m)
    d = np.array([[0.3, -0.2, -1.0], [-0.5, 0.1, -1.0], [0.0, 0.6, -1.0], [0.4, 0.4, -1.0], [-0.2, -0.5, -1.0]])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    for k, l in enumerate(d):
        lin = 0.8 * np.maximum(n @ l, 0) * m
        write_png(folder / f"im{k}.png", np.round(lin ** (1 / gamma) * 65535).astype(np.uint16))
    write_png(folder / "mask.png", (m * 255).astype(np.uint8))
    (folder / "lights.yaml").write_text(yaml.safe_dump({"lights": [{"direction": l.tolist()} for l in d]}))
    cfg = folder / "run.yaml"
    cfg.write_text(yaml.safe_dump({"data": {"format": "folder", "path": str(folder), "gamma": 3.0, "downsample": 2}}))
    return cfg


def test_cli_calibrate_response(tmp_path, capsys):
    """sfs-jax calibrate response CONFIG prints the exponent and writes response.json; it ignores the
    config's own gamma and downsample (it calibrates the files as stored); errors are one line, exit 2."""
    import json

    from sfs_jax.apps.cli import main

    cfg = _sphere_folder(tmp_path / "sphere", 1.8)
    out = tmp_path / "cal"
    assert main(["calibrate", "response", str(cfg), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    rep = json.loads((out / "response.json").read_text())
    assert abs(rep["gamma"] - 1.8) < 5e-3, rep
    assert f"gamma = {rep['gamma']:.4f}" in printed and "--set data.gamma=" in printed
    assert rep["ignored_config_response"] == 3.0 and rep["ignored_downsample"] == 2
    assert main(["calibrate", "response", str(cfg), "--out", str(out)]) == 2  # exists, no --overwrite
    err = capsys.readouterr().err
    assert "--overwrite" in err and err.count("\n") == 1
    demo = DEMO_CONFIG
    assert main(["calibrate", "response", str(demo), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "matte sphere" in err and err.count("\n") == 1 and not (tmp_path / "x").exists()


def test_response_exponent_check_flags_a_response_that_is_no_power_law(lambert_sphere):
    """A response with a shoulder (c = 1 - (1 - I)^1.5) fits some exponent, but the brighter
    pixels alone give another: not stable, so no single data.gamma describes it.  The sRGB curve
    (a power law bar its short linear toe) passes the check."""
    s, dirs = lambert_sphere
    from sfs_jax.io.images import srgb_to_linear

    lin = np.clip(s.images / s.images.max() * 0.9, 0, 1)
    cal = response_exponent_from_reference(1 - (1 - lin) ** 1.5, s.mask, dirs)
    assert not cal.stable(), (cal.gamma, cal.gamma_check)
    x = np.linspace(0, 1, 100001)
    cal = response_exponent_from_reference(np.interp(lin, srgb_to_linear(x), x), s.mask, dirs)
    assert cal.stable() and 2.1 < cal.gamma < 2.4, (cal.gamma, cal.gamma_check)


@pytest.mark.shared_data
def test_uw_gray_response_exponent():
    """The UW grey sphere from its mask's circle: exponent 1.11 (measured), but 1.01 from the
    pixels with n·l > 0.6 alone: not stable, so the UW configs use none.  Per-light intensities
    near equal, as the course's lights are."""
    if not UW.exists():
        pytest.skip("../shared/data not found (CI places it beside the clone)")
    from sfs_jax.io.uw_psm import load_uw_psm

    g = load_uw_psm(UW, "gray")
    cal = response_exponent_from_reference(g.images, g.mask, np.asarray(g.lights.direction))
    assert 1.08 < cal.gamma < 1.14, cal.gamma
    assert cal.rms < cal.rms_linear
    assert 0.97 < cal.gamma_check < 1.05 and not cal.stable(), cal.gamma_check
    A = cal.intensities.mean(-1)
    assert A.std() / A.mean() < 0.05
