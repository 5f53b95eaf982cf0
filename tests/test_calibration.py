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
    sphere_normals,
    sphere_normals_from_mask,
)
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
    E = light_intensities_from_reference(g.images.mean(-1), g.normals, g.mask, np.asarray(g.lights.direction))
    assert E.shape == (12,) and np.all(E > 0) and E.std() / E.mean() < 0.05
