"""Cameras: projection and back-projection, OpenCV distortion (Brown–Conrady and the rational
model), image undistortion, gradients through the distorted camera inside the renderer."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from sfs_jax.model.camera import (
    Distortion,
    OrthographicCamera,
    PinholeCamera,
    backproject,
    distort_points,
    pixel_grid,
    undistort_image,
    undistort_points,
    view_directions,
)
from sfs_jax.model.lights import PointLight, stack
from sfs_jax.model.reflectance import Material
from sfs_jax.model.render import SceneParams, render_terms

# Realistic lens coefficients (k1, k2, k3, p1, p2): a barrel-distorting webcam, a
# machine-vision lens with a mild pincushion term, and a stronger wide-angle lens.
LENSES = [
    dict(k1=-0.28, k2=0.07, k3=0.0, p1=2e-4, p2=-3e-4),
    dict(k1=0.12, k2=-0.25, k3=0.09, p1=-1e-3, p2=5e-4),
    dict(k1=-0.35, k2=0.15, k3=-0.03, p1=1e-3, p2=1e-3),
    # OpenCV's rational model (CALIB_RATIONAL_MODEL, 8 coefficients): a calibration whose numerator
    # and denominator partly cancel, and a wide-angle lens of the kind it is used for
    dict(k1=0.21, k2=-0.05, k3=0.002, p1=1e-3, p2=-5e-4, k4=0.3, k5=-0.02, k6=0.004),
    dict(k1=0.8, k2=-0.3, k3=0.02, p1=-4e-4, p2=8e-4, k4=1.2, k5=-0.2, k6=0.05),
]


def opencv_distort(x, y, k1, k2, k3, p1, p2, k4=0.0, k5=0.0, k6=0.0):
    """OpenCV's distortion model (cv::projectPoints documentation), written out independently."""
    r2 = x**2 + y**2
    radial = (1.0 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1.0 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x**2)
    yd = y * radial + p1 * (r2 + 2.0 * y**2) + 2.0 * p2 * x * y
    return xd, yd


def vga_camera(lens=None):
    return PinholeCamera(800.0, 810.0, 320.5, 240.2, None if lens is None else Distortion(**lens))


def test_pixel_grid_is_column_row():
    u, v = pixel_grid(3, 4)
    assert u.shape == v.shape == (3, 4)
    np.testing.assert_array_equal(u[0], [0, 1, 2, 3])
    np.testing.assert_array_equal(v[:, 0], [0, 1, 2])


def test_pinhole_project_backproject_round_trip(x64):
    cam = PinholeCamera(50.0, 55.0, 15.3, 11.7)
    h, w = 24, 32
    depth = 1.0 + 0.3 * jax.random.uniform(jax.random.PRNGKey(0), (h, w))
    X = backproject(cam, depth)
    np.testing.assert_allclose(X[..., 2], depth, rtol=0, atol=1e-15)
    u, v = cam.project(X)
    ug, vg = pixel_grid(h, w)
    np.testing.assert_allclose(u, ug, atol=1e-12)
    np.testing.assert_allclose(v, vg, atol=1e-12)
    # the ray through the principal point is the optical axis
    np.testing.assert_allclose(cam.rays(h, w)[0, 0], [-15.3 / 50.0, -11.7 / 55.0, 1.0], atol=1e-15)


@pytest.mark.parametrize("lens", LENSES)
def test_pinhole_round_trip_with_distortion(x64, lens):
    cam = vga_camera(lens)
    h, w = 48, 64  # the top-left corner of the VGA frame
    depth = jnp.full((h, w), 2.0)
    u, v = cam.project(backproject(cam, depth))
    ug, vg = pixel_grid(h, w)
    assert float(jnp.max(jnp.hypot(u - ug, v - vg))) < 1e-6


def test_view_directions_point_to_the_camera(x64):
    cam = PinholeCamera(40.0, 40.0, 8.0, 8.0)
    X = backproject(cam, jnp.full((16, 16), 3.0))
    view = view_directions(cam, X)
    np.testing.assert_allclose(jnp.linalg.norm(view, axis=-1), 1.0, atol=1e-14)
    np.testing.assert_allclose(jnp.cross(view, X), 0.0, atol=1e-14)
    assert bool(jnp.all(jnp.sum(view * X, -1) < 0))


def test_orthographic_camera(x64):
    cam = OrthographicCamera(0.25, 7.5, 5.0)
    h, w = 10, 16
    depth = 2.0 + jax.random.uniform(jax.random.PRNGKey(1), (h, w))
    X = backproject(cam, depth)
    ug, vg = pixel_grid(h, w)
    np.testing.assert_allclose(X[..., 0], 0.25 * (ug - 7.5), atol=1e-15)
    np.testing.assert_allclose(X[..., 1], 0.25 * (vg - 5.0), atol=1e-15)
    np.testing.assert_allclose(X[..., 2], depth, atol=0)
    u, v = cam.project(X)
    np.testing.assert_allclose(u, ug, atol=1e-12)
    np.testing.assert_allclose(v, vg, atol=1e-12)
    np.testing.assert_array_equal(view_directions(cam, X), np.broadcast_to([0.0, 0.0, -1.0], X.shape))


@pytest.mark.parametrize("lens", LENSES)
def test_distortion_matches_opencv_formula(x64, lens):
    x, y = np.meshgrid(np.linspace(-0.45, 0.45, 9), np.linspace(-0.33, 0.33, 7))
    xd, yd = Distortion(**lens).apply(jnp.asarray(x), jnp.asarray(y))
    xr, yr = opencv_distort(x, y, **lens)
    np.testing.assert_allclose(xd, xr, rtol=0, atol=1e-15)
    np.testing.assert_allclose(yd, yr, rtol=0, atol=1e-15)


@pytest.mark.parametrize("lens", LENSES)
def test_distort_undistort_points_round_trip(x64, lens):
    """Undistortion inverts distortion to 1e-6 px over the whole VGA frame (corners included)."""
    cam = vga_camera(lens)
    u, v = np.meshgrid(np.linspace(0, 639, 41), np.linspace(0, 479, 31))
    ud, vd = distort_points(cam, jnp.asarray(u), jnp.asarray(v))
    assert float(jnp.max(jnp.hypot(ud - u, vd - v))) > 1.0  # the lens does move the points
    ub, vb = undistort_points(cam, ud, vd)
    assert float(jnp.max(jnp.hypot(ub - u, vb - v))) < 1e-6
    # and the other way round, starting from distorted pixels
    ub, vb = undistort_points(cam, jnp.asarray(u), jnp.asarray(v))
    uf, vf = distort_points(cam, ub, vb)
    assert float(jnp.max(jnp.hypot(uf - u, vf - v))) < 1e-6


def test_rational_projection_by_hand(x64):
    """X = (0.4, -0.2, 2): x = 0.2, y = -0.1, r² = 0.05; k1..k6 = 0.1, 0.2, 0.4, 0.5, 0, 0 and
    p1, p2 = 0.01, 0.02 give R = (1 + 0.005 + 0.0005 + 0.00005) / (1 + 0.025) = 1.00555 / 1.025,
    Δx = 2·0.01·0.2·(−0.1) + 0.02·(0.05 + 0.08) = 0.0022, Δy = 0.01·(0.05 + 0.02) + 2·0.02·0.2·(−0.1)
    = −0.0001; u = 320.5 + 800 (0.2 R + Δx), v = 240.2 + 810 (−0.1 R + Δy)."""
    lens = Distortion(k1=0.1, k2=0.2, k3=0.4, p1=0.01, p2=0.02, k4=0.5)
    u, v = PinholeCamera(800.0, 810.0, 320.5, 240.2, lens).project(jnp.array([0.4, -0.2, 2.0]))
    R = 1.00555 / 1.025
    assert abs(float(u) - (320.5 + 800 * (0.2 * R + 0.0022))) < 1e-10
    assert abs(float(v) - (240.2 + 810 * (-0.1 * R - 0.0001))) < 1e-10
    # and a few more points against the formula written out independently (k5, k6 too)
    lens = dict(k1=0.1, k2=0.2, k3=0.4, p1=0.01, p2=0.02, k4=0.5, k5=-0.1, k6=0.03)
    X = np.array([[0.1, 0.05, 1.0], [-0.3, 0.2, 1.5], [0.25, -0.4, 2.0], [0.0, 0.0, 3.0]])
    u, v = vga_camera(lens).project(jnp.asarray(X))
    xd, yd = opencv_distort(X[:, 0] / X[:, 2], X[:, 1] / X[:, 2], **lens)
    np.testing.assert_allclose(u, 800.0 * xd + 320.5, rtol=0, atol=1e-10)
    np.testing.assert_allclose(v, 810.0 * yd + 240.2, rtol=0, atol=1e-10)


@pytest.mark.parametrize("lens", LENSES)
def test_distortion_jacobian(x64, lens):
    """The Newton step's hand-written Jacobian is forward-mode's."""
    d = Distortion(**lens)
    x, y = jnp.meshgrid(jnp.linspace(-0.45, 0.45, 7), jnp.linspace(-0.33, 0.33, 5))
    a, b, dd = d.jacobian(x, y)
    (ax, cx), (bx, dy) = (jax.jvp(d.apply, (x, y), t)[1] for t in ((1.0 + 0 * x, 0 * y), (0 * x, 1.0 + 0 * y)))
    for got, want in ((a, ax), (b, bx), (b, cx), (dd, dy)):
        np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-15)


def _lens(c):
    return Distortion(**dict(zip(("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"), c)))


C8 = jnp.array([0.21, -0.05, 1e-3, -5e-4, 0.002, 0.3, -0.02, 0.004])  # k1 k2 p1 p2 k3 k4 k5 k6


def test_check_grads_rays_and_projection(x64):
    """Reverse-mode gradients of the rays (undistortion: fixed point + Newton) in the 8
    coefficients, and of the distorted projection in the points and the coefficients."""
    check_grads(lambda c: PinholeCamera(9.0, 9.5, 3.5, 2.5, _lens(c)).rays(5, 6), (C8,), order=1, modes=("rev",))
    X = jnp.array([[0.3, -0.2, 1.1], [-0.25, 0.15, 0.9]])
    check_grads(
        lambda X, c: jnp.stack(PinholeCamera(9.0, 9.5, 3.5, 2.5, _lens(c)).project(X)), (X, C8), order=1, modes=("rev",)
    )


def test_check_grads_render_through_distorted_camera(x64):
    """The renderer's images, through backproject/normals of the distorted camera, in depth and
    in the 8 coefficients (the gradients the fit and a calibration refinement take)."""
    h, w = 5, 6
    v, u = np.mgrid[:h, :w].astype(float)
    depth = jnp.asarray(2.0 - 0.1 * np.exp(-((u - 2.5) ** 2 + (v - 2.0) ** 2) / 5.0))
    lights = stack([PointLight(p) for p in [(0.6, 0.0, 0.1), (-0.4, 0.5, 0.0)]])
    material = Material(jnp.full((h, w), 0.7), specular=0.0, shininess=8.0, ambient=0.0, lobe="blinn_phong")

    def images(z, c):
        params = SceneParams(z, material, lights, jnp.ones(2))
        return render_terms(params, PinholeCamera(7.0, 7.5, 2.5, 2.0, _lens(c)))["images"]

    assert float(jnp.max(jnp.abs(images(depth, C8) - images(depth, 0 * C8)))) > 1e-3  # the lens matters
    check_grads(images, (depth, C8), order=1, modes=("rev",))


def _interior(cam, h, w, margin=1.0):
    """Output pixels whose source point distort(u, v) lies inside the distorted image."""
    ug, vg = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    ud, vd = (np.asarray(a) for a in distort_points(cam, jnp.asarray(ug), jnp.asarray(vg)))
    return (ud > margin) & (ud < w - 1 - margin) & (vd > margin) & (vd < h - 1 - margin)


def test_undistort_image_samples_at_the_distorted_pixel(x64):
    """An image affine in the distorted coordinates is interpolated exactly by bilinear
    resampling, so undistortion must return a + b·u_d(u, v) + c·v_d(u, v) to rounding."""
    h, w = 48, 64
    cam = PinholeCamera(55.0, 56.0, 31.7, 23.4, Distortion(**LENSES[2]))
    ug, vg = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    distorted = 0.1 + 0.01 * ug + 0.015 * vg
    ud, vd = distort_points(cam, jnp.asarray(ug), jnp.asarray(vg))
    expected = 0.1 + 0.01 * np.asarray(ud) + 0.015 * np.asarray(vd)
    inside = _interior(cam, h, w)
    err = np.abs(undistort_image(cam, distorted) - expected)[inside]
    assert err.max() < 1e-12


def test_undistort_image_recovers_the_pinhole_image(x64):
    """Synthesise the distorted image D = f∘undistort of a smooth pattern f, undistort it,
    compare with f.  Bilinear interpolation of D on the unit grid errs by at most
    (max|D_uu| + max|D_vv|)/8, the maxima taken from second differences on a 4× finer grid."""
    lens = LENSES[2]
    h, w = 96, 128
    cam = PinholeCamera(110.0, 112.0, 63.2, 47.6, Distortion(**lens))
    ku, kv = 2 * np.pi / 23.0, 2 * np.pi / 17.0

    def pattern(u, v):
        return 0.5 + 0.25 * np.sin(ku * u + 0.3) + 0.2 * np.cos(kv * v - 0.7)

    def distorted_pattern(ud, vd):
        u, v = undistort_points(cam, jnp.asarray(ud), jnp.asarray(vd))
        return pattern(np.asarray(u), np.asarray(v))

    step = 0.25
    uf, vf = np.meshgrid(np.arange(0, w - 1 + step / 2, step), np.arange(0, h - 1 + step / 2, step))
    fine = distorted_pattern(uf, vf)
    d_uu = np.abs(np.diff(fine, 2, axis=1)).max() / step**2
    d_vv = np.abs(np.diff(fine, 2, axis=0)).max() / step**2
    bound = (d_uu + d_vv) / 8

    ug, vg = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    distorted = distorted_pattern(ug, vg)
    ideal = pattern(ug, vg)
    inside = _interior(cam, h, w)
    assert inside.mean() > 0.8
    # the lens moves the pattern far more than the interpolation error: undistortion matters
    assert np.abs(distorted - ideal)[inside].max() > 10 * bound
    for image in (distorted, np.stack([distorted, 1.0 - distorted], -1)):
        out = undistort_image(cam, image)
        assert out.shape == image.shape and out.dtype == image.dtype
        grey = out if image.ndim == 2 else out[..., 0]
        assert np.abs(grey - ideal)[inside].max() < bound
    np.testing.assert_allclose(out[..., 1], 1.0 - out[..., 0], atol=1e-12)


@pytest.mark.parametrize("bad", [0.0, -100.0, float("nan")])
def test_invalid_intrinsics_raise(bad):
    with pytest.raises(ValueError, match="fx"):
        PinholeCamera(bad, 100.0, 10.0, 10.0)
    with pytest.raises(ValueError, match="fy"):
        PinholeCamera(100.0, bad, 10.0, 10.0)
    with pytest.raises(ValueError, match="scale"):
        OrthographicCamera(bad, 10.0, 10.0)


def test_distortion_coefficients_can_be_traced():
    """Arrays of coefficients pass through jit and get gradients (calibration refinement)."""
    lens = Distortion(k1=jnp.asarray(-0.2), k2=jnp.asarray(0.05))
    cam = PinholeCamera(30.0, 30.0, 7.5, 7.5, lens)
    rays = eqx.filter_jit(lambda c: c.rays(16, 16))(cam)
    np.testing.assert_allclose(rays, cam.rays(16, 16), atol=1e-6)
    assert float(jnp.max(jnp.abs(rays - PinholeCamera(30.0, 30.0, 7.5, 7.5).rays(16, 16)))) > 1e-3

    def corner_ray(k1):
        c = PinholeCamera(30.0, 30.0, 7.5, 7.5, Distortion(k1=k1))
        return c.rays(16, 16)[0, 0, 0]

    g = jax.grad(corner_ray)(-0.2)
    assert np.isfinite(g) and g != 0.0
