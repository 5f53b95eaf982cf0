"""Masks, downsampling, undistortion and direct/global separation."""

from __future__ import annotations

import numpy as np
import pytest

from sfs_jax.model.camera import (
    Distortion,
    OrthographicCamera,
    PinholeCamera,
    backproject,
    undistort_points,
)
from sfs_jax.model.lights import DirectionalLight, stack
from sfs_jax.preprocess import (
    auto_mask,
    block_mean,
    downsample,
    downsample_cuts,
    separate_direct_global,
    undistort_scene,
)
from sfs_jax.scene import DataError, Scene, Truth
from sfs_jax.synthetic import make_scene


def disc(h, w, cx, cy, r):
    v, u = np.mgrid[:h, :w]
    return (u - cx) ** 2 + (v - cy) ** 2 < r * r


def _scene(camera, h=32, w=40, k=2, depth=None):
    rng = np.random.default_rng(0)
    mask = disc(h, w, w / 2, h / 2, 12)
    n = rng.normal(size=(h, w, 3))
    n[..., 2] = -np.abs(n[..., 2]) - 1
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return Scene(
        images=rng.random((k, h, w, 3)).astype(np.float32),
        mask=mask,
        camera=camera,
        lights=stack([DirectionalLight([0, 0, -1.0]) for _ in range(k)]),
        valid=rng.random((k, h, w)) > 0.1,
        truth=Truth(
            depth=depth if depth is not None else np.full((h, w), 2.0, np.float32),
            normals=n.astype(np.float32),
            albedo=rng.random((h, w)).astype(np.float32),
        ),
    ).validate()


def test_auto_mask_otsu_recovers_disc():
    rng = np.random.default_rng(1)
    truth = disc(48, 64, 30.2, 22.7, 15.0)
    imgs = 0.1 + 0.6 * truth[None] * rng.uniform(0.5, 1.0, (4, 48, 64)) + rng.normal(0, 0.02, (4, 48, 64))
    imgs[:, 5, 5] = 0.9  # a hot pixel: removed as a small object / not the largest component
    m = auto_mask(imgs)
    iou = (m & truth).sum() / (m | truth).sum()
    assert iou > 0.97 and not m[5, 5]
    m_rgb = auto_mask(np.repeat(imgs[..., None], 3, -1))
    np.testing.assert_array_equal(m_rgb, m)
    with pytest.raises(DataError, match="threshold"):
        auto_mask(imgs, threshold=5.0)
    with pytest.raises(ValueError, match="shape"):
        auto_mask(np.zeros(5))


def test_auto_mask_of_a_sphere_capture_is_its_silhouette():
    """Eight point-lit images of the synthetic sphere with a dim background and noise: the
    automatic mask is the sphere's silhouette (IoU > 0.95), though the attached shadows darken a
    different part of it in each image."""
    s = make_scene("sphere", size=64, num_lights=8, noise=0.01, seed=4)
    rng = np.random.default_rng(4)
    images = 0.04 + 0.7 * s.images + rng.normal(0, 0.01, s.images.shape)
    m = auto_mask(images)
    assert (m & s.mask).sum() / (m | s.mask).sum() > 0.95
    assert 0.3 < s.mask.mean() < 0.9  # a silhouette, not the whole frame


def test_block_mean():
    a = np.arange(24.0).reshape(4, 6)
    np.testing.assert_allclose(block_mean(a, 2), [[3.5, 5.5, 7.5], [15.5, 17.5, 19.5]])
    np.testing.assert_allclose(block_mean(a[None], 3, (1, 2)), [[[7.0, 10.0]]])  # cropped to 3×6


@pytest.mark.parametrize("factor", [2, 3])
def test_downsample_orthographic_keeps_geometry(factor):
    h, w = 32, 40
    v, u = np.mgrid[:h, :w]
    depth = (3.0 + 0.01 * u - 0.02 * v).astype(np.float32)  # a plane: block means are exact
    cam = OrthographicCamera(0.5, 19.5, 15.5)
    s = _scene(cam, h, w, depth=depth)
    d = downsample(s, factor)
    hh, ww = h // factor, w // factor
    assert d.images.shape == (2, hh, ww, 3) and d.mask.shape == (hh, ww) and d.valid.shape == (2, hh, ww)
    pts_new = np.asarray(backproject(d.camera, d.truth.depth))
    pts_old = block_mean(np.asarray(backproject(cam, s.truth.depth)), factor)
    np.testing.assert_allclose(pts_new, pts_old, atol=1e-5)
    np.testing.assert_allclose(d.images[1], block_mean(s.images[1], factor), rtol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(d.truth.normals[d.mask], axis=-1), 1.0, atol=1e-5)
    # a downsampled pixel is in the mask / valid only where its whole block is
    assert not np.any(d.mask & ~(block_mean(s.mask.astype(float), factor) == 1))
    assert d.mask.sum() > 0.5 * s.mask.sum() / factor**2


def test_downsample_pinhole_projects_consistently():
    cam = PinholeCamera(60.0, 62.0, 19.2, 15.7, Distortion(k1=0.01))
    s = _scene(cam)
    d = downsample(s, 2)
    X = np.array([[0.1, -0.2, 2.0], [-0.3, 0.05, 2.5]])
    u, v = (np.asarray(a) for a in cam.project(X))
    u2, v2 = (np.asarray(a) for a in d.camera.project(X))
    np.testing.assert_allclose(u2, (u - 0.5) / 2, atol=1e-5)  # new pixel u' ↔ old 2u' + 1/2
    np.testing.assert_allclose(v2, (v - 0.5) / 2, atol=1e-5)
    assert float(d.camera.distortion.k1) == 0.01
    # constant depth: back-projected points are the block means of the old ones
    np.testing.assert_allclose(
        np.asarray(backproject(d.camera, d.truth.depth)),
        block_mean(np.asarray(backproject(cam, s.truth.depth)), 2),
        atol=1e-5,
    )
    assert downsample(s, 1) is s
    with pytest.raises(ValueError, match="factor"):
        downsample(s, 1.5)
    with pytest.raises(DataError, match="smaller factor"):
        downsample(s, 16)


@pytest.mark.parametrize(
    "lens",
    [
        dict(k1=-0.3, k2=0.05, p1=0.003),
        # OpenCV's rational model: all 8 coefficients reach the resampling
        dict(k1=-0.3, k2=0.05, p1=0.003, p2=-0.002, k3=0.01, k4=0.4, k5=-0.1, k6=0.02),
    ],
    ids=["brown-conrady", "rational"],
)
def test_undistort_scene_recovers_ideal_image(lens):
    h, w = 40, 48
    cam = PinholeCamera(50.0, 50.0, 23.5, 19.5, Distortion(**lens))

    def ideal(u, v):
        return 0.5 + 0.25 * np.sin(u / 5.0) * np.cos(v / 6.0)

    # the distorted image at pixel (ud, vd) shows the ideal image at its undistorted position
    vd, ud = np.mgrid[:h, :w].astype(np.float64)
    ui, vi = (np.asarray(a) for a in undistort_points(cam, ud, vd))
    distorted = ideal(ui, vi).astype(np.float32)
    s = _scene(cam, h, w, k=1)
    s = Scene(
        images=np.stack([distorted])[..., None].repeat(3, -1), mask=np.ones((h, w), bool), camera=cam, lights=s.lights
    ).validate()
    out = undistort_scene(s)
    assert out.camera.distortion.is_identity and out.mask.dtype == bool
    v, u = np.mgrid[:h, :w]
    inner = (np.abs(u - 23.5) < 18) & (np.abs(v - 19.5) < 14)  # away from the borders the warp clamps
    before = np.abs(distorted - ideal(u, v))[inner].max()
    after = np.abs(out.images[0, ..., 1] - ideal(u, v))[inner].max()
    assert after < 3e-3 and after < 0.1 * before, (after, before)
    ortho = _scene(OrthographicCamera(1.0, 0.0, 0.0))
    assert undistort_scene(ortho) is ortho


@pytest.mark.parametrize("alpha, shifts", [(0.5, 2), (0.25, 4), (1 / 3, 3)])
def test_separate_direct_global(alpha, shifts):
    rng = np.random.default_rng(2)
    Ld, Lg = rng.random((16, 20, 3)), rng.random((16, 20, 3))
    # a stripe pattern lit on 1 of every `shifts` columns, shifted once per image: every pixel is
    # lit in exactly one image; the global part sees the lit fraction α = 1/shifts
    u = np.arange(20)[None, :, None]
    imgs = np.stack([Ld * ((u + s) % shifts == 0) + alpha * Lg for s in range(shifts)])
    d, g = separate_direct_global(imgs, lit_fraction=alpha)
    np.testing.assert_allclose(d, Ld, atol=1e-12)
    np.testing.assert_allclose(g, Lg, atol=1e-12)
    with pytest.raises(ValueError, match="lit_fraction"):
        separate_direct_global(imgs, lit_fraction=1.0)
    with pytest.raises(ValueError, match="N >= 2"):
        separate_direct_global(imgs[:1])


def test_downsampled_cuts_keep_the_pairs_that_cross_between_blocks():
    cuts = np.zeros((2, 8, 8), bool)
    cuts[0, 5, 3] = True  # (3, 5)-(4, 5): from block (1, 2) into block (2, 2) at factor 2
    cuts[0, 2, 2] = True  # (2, 2)-(3, 2): inside block (1, 1)
    cuts[1, 3, 6] = True  # (6, 3)-(6, 4): from block (3, 1) into (3, 2)
    got = downsample_cuts(cuts, 2)
    assert got.shape == (2, 4, 4)
    assert np.argwhere(got[0]).tolist() == [[2, 1]]
    assert np.argwhere(got[1]).tolist() == [[1, 3]]
