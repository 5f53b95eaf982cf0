"""Depth-map geometry: normals of analytic surfaces, orientation, mask borders, gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from sfs_jax.model.camera import OrthographicCamera, PinholeCamera, backproject
from sfs_jax.model.geometry import (
    depth_gradients,
    neighbour_distances,
    normals_from_depth,
    pixels_at_cuts,
    shift,
)


def angle(a, b):
    """Angle between unit vectors, accurate near 0 (atan2 of |a×b| and a·b)."""
    a, b = np.asarray(a), np.asarray(b)
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, -1))


def holey_mask(h, w):
    """A mask with a square hole, a one-pixel hole, a one-pixel-wide bar and an isolated pixel."""
    m = np.ones((h, w), bool)
    m[3:7, 4:9] = False
    m[10, 12] = False
    m[:, 15] = False
    m[:, 17] = False  # column 16 is a one-pixel-wide strip (no u-neighbours)
    m[13:16, 2:5] = False
    m[14, 3] = True  # an isolated pixel: no neighbours at all
    return m


def has_neighbours(mask):
    """Pixels with at least one mask neighbour along u and one along v (a difference exists)."""
    p = np.pad(mask, 1)
    along_u = p[1:-1, :-2] | p[1:-1, 2:]
    along_v = p[:-2, 1:-1] | p[2:, 1:-1]
    return mask & along_u & along_v


def plane_depth(camera, h, w, normal, c):
    """Depth of the plane n·X = c along the camera rays: z = c / (n·d)."""
    d = np.asarray(camera.rays(h, w))
    return c / (d @ normal)


def sphere_depth(camera, size, centre, radius):
    """Depth, mask and true outward normals of the near side of a sphere."""
    d = np.asarray(camera.rays(size, size))
    dc, dd = d @ centre, np.sum(d * d, -1)
    disc = dc**2 - dd * (centre @ centre - radius**2)
    mask = disc > 0
    z = np.where(mask, (dc - np.sqrt(np.where(mask, disc, 0.0))) / dd, centre[2])
    X = z[..., None] * d
    return z, mask, (X - centre) / radius, X


def test_shift_moves_and_fills():
    x = jnp.arange(12.0).reshape(3, 4)
    np.testing.assert_array_equal(shift(x, 1, 0), [[1, 2, 3, 0], [5, 6, 7, 0], [9, 10, 11, 0]])
    np.testing.assert_array_equal(shift(x, 0, -1, fill=-1), [[-1] * 4, [0, 1, 2, 3], [4, 5, 6, 7]])


@pytest.mark.parametrize("tilt, azimuth", [(0.6, 0.3), (0.9, -2.0), (0.0, 0.0)])
def test_plane_normals_exact_with_one_sided_differences(x64, tilt, azimuth):
    """A tilted plane seen by a wide-angle camera: exact normals wherever a difference exists
    along both axes of a mask with holes, one-sided differences at the borders included."""
    h, w = 20, 24
    cam = PinholeCamera(18.0, 19.0, 11.2, 9.7)  # about 67° × 55° field of view
    N = np.array([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), -np.cos(tilt)])
    z = plane_depth(cam, h, w, N, c=-1.5 * np.cos(tilt) - 0.1)
    assert z.min() > 0
    mask = holey_mask(h, w)
    n = normals_from_depth(cam, jnp.asarray(z), jnp.asarray(mask))
    ok = has_neighbours(mask)
    assert (~ok & mask).sum() == 1 + 20  # the isolated pixel and the one-pixel strip
    err = angle(n, N)[ok]
    assert err.max() < 1e-12


def test_orthographic_plane_normals_exact(x64):
    cam = OrthographicCamera(0.5, 10.0, 8.0)
    v, u = np.mgrid[0:20, 0:24].astype(float)
    zu, zv = 0.3, -0.7  # depth per pixel step
    z = 5.0 + zu * u + zv * v
    n = normals_from_depth(cam, jnp.asarray(z), jnp.asarray(holey_mask(20, 24)))
    N = np.array([zu, zv, -0.5]) / np.linalg.norm([zu, zv, -0.5])
    assert angle(n, N)[has_neighbours(holey_mask(20, 24))].max() < 1e-12


def _sphere_error(size, max_view_angle):
    cam = PinholeCamera(1.2 * size, 1.2 * size, (size - 1) / 2, (size - 1) / 2)
    z, mask, N, X = sphere_depth(cam, size, np.array([0.05, -0.03, 3.0]), 1.0)
    n = normals_from_depth(cam, jnp.asarray(z), jnp.asarray(mask))
    view = -X / np.linalg.norm(X, axis=-1, keepdims=True)
    away_from_rim = mask & (np.sum(N * view, -1) > np.cos(np.radians(max_view_angle)))
    return angle(n, N)[away_from_rim].max()


def test_sphere_normals_second_order(x64):
    """Sphere of radius 1 at distance 3: central differences err by O(h²), h the pixel footprint
    over the radius.  At 256² the sphere is ~108 px in radius and the error where the surface is
    within 45° of the view direction is ~6e-5 rad (measured); one-sided rim pixels are excluded.
    Halving the pixel size must cut the error about fourfold."""
    err_128, err_256 = _sphere_error(128, 45.0), _sphere_error(256, 45.0)
    assert err_256 < 1e-4
    assert 3.5 < err_128 / err_256 < 4.5


def test_orientation_faces_the_camera(x64):
    """n·X < 0 for any depth map with z > 0, however rough (here up to 45% jumps per pixel)."""
    h, w = 16, 20
    cam = PinholeCamera(15.0, 15.0, 9.5, 7.5)
    z = 1.0 + 0.9 * jax.random.uniform(jax.random.PRNGKey(3), (h, w))
    for mask in (None, jnp.asarray(holey_mask(h, w))):
        n = normals_from_depth(cam, z, mask)
        assert bool(jnp.all(jnp.sum(n * backproject(cam, z), -1) < 0))
        np.testing.assert_allclose(jnp.linalg.norm(n, axis=-1), 1.0, atol=1e-14)


def test_mask_borders_give_finite_unit_normals():
    """float32, mask with holes, a one-pixel strip, an isolated pixel, zero depth outside."""
    h, w = 20, 24
    cam = PinholeCamera(30.0, 30.0, 11.5, 9.5)
    mask = holey_mask(h, w)
    v, u = np.mgrid[0:h, 0:w]
    z = np.where(mask, 2.0 + 0.02 * u - 0.01 * v + 0.1 * np.sin(u / 3.0), 0.0).astype(np.float32)
    n = normals_from_depth(cam, jnp.asarray(z), jnp.asarray(mask))
    assert n.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(n)))
    np.testing.assert_allclose(jnp.linalg.norm(n, axis=-1)[mask], 1.0, atol=1e-6)
    # the isolated pixel has no neighbours: its normal is the fronto-parallel (0, 0, -1)
    np.testing.assert_allclose(n[14, 3], [0.0, 0.0, -1.0], atol=1e-7)


def test_flat_depth_gives_minus_z(x64):
    cam = PinholeCamera(25.0, 26.0, 7.3, 5.1)
    n = normals_from_depth(cam, jnp.full((12, 16), 2.5), jnp.asarray(holey_mask(20, 24)[:12, :16]))
    np.testing.assert_allclose(n, np.broadcast_to([0.0, 0.0, -1.0], n.shape), atol=1e-15)
    n = normals_from_depth(OrthographicCamera(0.1, 0.0, 0.0), jnp.full((12, 16), 2.5))
    np.testing.assert_allclose(n, np.broadcast_to([0.0, 0.0, -1.0], n.shape), atol=0)


def test_depth_gradients_central_and_one_sided(x64):
    z = jnp.asarray(np.arange(6.0) ** 2)[None, :].repeat(3, 0)
    mask = jnp.ones((3, 6), bool).at[:, 3].set(False)
    zu, zv = depth_gradients(z, mask)
    # u: one-sided at the image border (0→1), central inside, one-sided next to the hole
    np.testing.assert_allclose(zu[0], [1.0, 2.0, 4.0 - 1.0, 0.0, 25.0 - 16.0, 25.0 - 16.0])
    np.testing.assert_allclose(zv, 0.0)


def test_neighbour_distances(x64):
    h, w = 6, 7
    cam = PinholeCamera(10.0, 11.0, 3.0, 2.5)
    z = 1.0 + 0.2 * jax.random.uniform(jax.random.PRNGKey(4), (h, w))
    X = backproject(cam, z)
    mask = jnp.ones((h, w), bool).at[2, 3].set(False)
    du, dv = neighbour_distances(X, mask)
    np.testing.assert_allclose(
        du[:, :-1][np.asarray(mask[:, :-1] & mask[:, 1:])],
        np.linalg.norm(X[:, 1:] - X[:, :-1], axis=-1)[np.asarray(mask[:, :-1] & mask[:, 1:])],
        rtol=1e-14,
    )
    np.testing.assert_allclose(
        dv[:-1][np.asarray(mask[:-1] & mask[1:])],
        np.linalg.norm(X[1:] - X[:-1], axis=-1)[np.asarray(mask[:-1] & mask[1:])],
        rtol=1e-14,
    )
    assert np.all(np.isinf(du[:, -1])) and np.all(np.isinf(dv[-1]))
    assert np.isinf(du[2, 2]) and np.isinf(du[2, 3]) and np.isinf(dv[1, 3]) and np.isinf(dv[2, 3])
    inv_du = lambda z: jnp.where(jnp.isfinite(du), 1.0 / neighbour_distances(backproject(cam, z), mask)[0], 0.0)
    g = jax.jit(jax.grad(lambda z: jnp.sum(inv_du(z))))(z)
    assert bool(jnp.all(jnp.isfinite(g)))


# ----------------------------------------------------------------------------- gradients

CAMERAS = [PinholeCamera(14.0, 15.0, 5.2, 4.1), OrthographicCamera(0.2, 5.0, 4.0)]


def _depths(h, w):
    v, u = np.mgrid[0:h, 0:w].astype(float)
    smooth = 2.0 + 0.05 * u - 0.03 * v + 0.1 * np.sin(u / 2.0) * np.cos(v / 3.0)
    patch = smooth.copy()
    patch[2:6, 3:8] = patch[4, 5]  # a zero-gradient patch inside a curved surface
    return {"smooth": smooth, "flat": np.full((h, w), 2.0), "patch": patch}


# The step: the normals vary on the scale of the pixel footprint z/f ≈ 0.14 and check_grads'
# random tangent has norm ≈ √(HW) ≈ 10, so its default step 1e-4 moves the depth by ~1e-3 and
# leaves a truncation error (1e-3/0.14)² ≈ 5e-5, above its float64 tolerance 1e-5.  A step of
# 1e-5 brings that to 5e-7 at the same (default) tolerance.
EPS = 1e-5
GRAD_CASES = [
    ("pinhole", "smooth", False),
    ("pinhole", "smooth", True),
    ("pinhole", "flat", True),
    ("pinhole", "patch", True),
    ("orthographic", "flat", False),
    ("orthographic", "patch", True),
]


@pytest.mark.parametrize("camera, kind, masked", GRAD_CASES)
def test_normals_check_grads(x64, camera, kind, masked):
    h, w = 9, 11
    camera = CAMERAS[0] if camera == "pinhole" else CAMERAS[1]
    z = jnp.asarray(_depths(h, w)[kind])
    mask = jnp.asarray(holey_mask(20, 24)[3 : 3 + h, :w]) if masked else None
    f = jax.jit(lambda z: normals_from_depth(camera, z, mask))
    check_grads(f, (z,), order=2, modes=("fwd", "rev"), eps=EPS)


def test_isolated_pixels_have_finite_gradients(x64):
    """Pixels with no mask neighbours (zero-length difference vectors) and zero depth outside
    the mask: the Jacobian and a Hessian-vector product are finite everywhere."""
    h, w = 8, 8
    cam = CAMERAS[0]
    mask = np.zeros((h, w), bool)
    mask[1, 1] = mask[4, 6] = mask[6, 2] = True  # isolated
    mask[3, 2:5] = True  # a one-pixel-high bar
    z = jnp.asarray(np.where(mask, 1.5, 0.0))
    jac = jax.jit(jax.jacrev(lambda z: normals_from_depth(cam, z, jnp.asarray(mask))))(z)
    assert bool(jnp.all(jnp.isfinite(jac)))
    scalar = lambda z: jnp.sum(normals_from_depth(cam, z, jnp.asarray(mask)) * jnp.array([0.3, -0.2, 0.9]))
    hvp = jax.jit(lambda z: jax.jvp(jax.grad(scalar), (z,), (jnp.ones_like(z),))[1])(z)
    assert bool(jnp.all(jnp.isfinite(hvp)))
    bar = jax.jit(lambda zi: normals_from_depth(cam, z.at[3, 2:5].set(zi), jnp.asarray(mask)))
    check_grads(bar, (jnp.array([1.5, 1.6, 1.55]),), order=2, modes=("fwd", "rev"), eps=EPS)


def test_log_depth_parametrisation(x64):
    """normals_from_depth(exp(log z)) is smooth in log z: finite gradients, check_grads passes."""
    h, w = 9, 11
    cam = CAMERAS[0]
    logz = jnp.log(jnp.asarray(_depths(h, w)["patch"]))
    mask = jnp.asarray(holey_mask(20, 24)[3 : 3 + h, :w])
    f = jax.jit(lambda lz: normals_from_depth(cam, jnp.exp(lz), mask))
    jac = jax.jit(jax.jacfwd(f))(logz)
    assert bool(jnp.all(jnp.isfinite(jac)))
    check_grads(f, (logz,), order=2, modes=("fwd", "rev"), eps=EPS)


# ----------------------------------------------------------------------------- discontinuities


def _step_depth(h, w, edge):
    """Two fronto-parallel planes, z = 2 left of column ``edge`` + 1 and z = 1.5 from there, and
    the cuts (cut_u, cut_v) of the pairs that span the step."""
    z = np.where(np.arange(w)[None, :] > edge, 1.5, 2.0) * np.ones((h, w))
    cuts = np.zeros((2, h, w), bool)
    cuts[0, :, edge] = True
    return z, cuts


def test_cut_pairs_are_differenced_one_sided(x64):
    z, cuts = _step_depth(5, 8, 3)
    zu, zv = depth_gradients(jnp.asarray(z), None, tuple(jnp.asarray(c) for c in cuts))
    np.testing.assert_allclose(zu, 0.0)  # each side is flat: nothing of the step leaks in
    np.testing.assert_allclose(zv, 0.0)
    zu_uncut, _ = depth_gradients(jnp.asarray(z))
    assert np.abs(np.asarray(zu_uncut)[:, 3:5]).min() > 0.2  # without cuts the step tilts its neighbours
    # NumPy in, NumPy out, the same values
    zu_np, _ = depth_gradients(z, np.ones(z.shape, bool), tuple(cuts))
    assert isinstance(zu_np, np.ndarray)
    np.testing.assert_allclose(zu_np, zu)


def test_cut_normals_are_the_planes_and_isolated_strips_stay_finite(x64):
    cam = PinholeCamera(20.0, 20.0, 3.5, 2.0)
    z, cuts = _step_depth(5, 8, 3)
    cuts[0, :, 4] = True  # column 4 cut on both sides: no u-neighbour left
    n = normals_from_depth(cam, jnp.asarray(z), None, tuple(jnp.asarray(c) for c in cuts))
    assert bool(jnp.all(jnp.isfinite(n)))
    np.testing.assert_allclose(n, np.broadcast_to([0.0, 0.0, -1.0], n.shape), atol=1e-12)
    assert np.asarray(pixels_at_cuts(tuple(cuts), np.ones(z.shape, bool))).sum(1).tolist() == [3] * 5


@pytest.mark.parametrize("camera", ["pinhole", "orthographic"])
def test_normals_with_cuts_check_grads(x64, camera):
    """Gradients through one-sided differences at a cut, and at a pixel cut off on both sides."""
    h, w = 9, 11
    camera = CAMERAS[0] if camera == "pinhole" else CAMERAS[1]
    z = _depths(h, w)["smooth"]
    z[:, 6:] -= 0.3
    cuts = np.zeros((2, h, w), bool)
    cuts[0, :, 5] = True
    cuts[0, 4, 6] = cuts[1, 4, 6] = cuts[1, 3, 6] = True  # pixel (6, 4): only its left pair is left
    cuts = tuple(jnp.asarray(c) for c in cuts)
    mask = jnp.asarray(holey_mask(20, 24)[3 : 3 + h, :w])
    f = jax.jit(lambda z: normals_from_depth(camera, z, mask, cuts))
    check_grads(f, (jnp.asarray(z),), order=2, modes=("fwd", "rev"), eps=EPS)


def test_neighbour_distances_are_infinite_across_cuts(x64):
    cam = PinholeCamera(10.0, 11.0, 3.0, 2.5)
    z, cuts = _step_depth(4, 6, 2)
    X = backproject(cam, jnp.asarray(z))
    du, dv = neighbour_distances(X, jnp.ones(z.shape, bool), tuple(jnp.asarray(c) for c in cuts))
    assert np.all(np.isinf(np.asarray(du)[:, 2])) and np.all(np.isfinite(np.asarray(du)[:, :2]))
    assert np.all(np.isfinite(np.asarray(dv)[:-1]))
