"""Classical photometric stereo: Woodham least squares and iterated near-light PS."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from sfs_jax.baselines import near_light_ps, woodham
from sfs_jax.model.camera import PinholeCamera
from sfs_jax.model.geometry import normals_from_depth
from sfs_jax.model.lights import PointLight, PowerFalloff, stack
from sfs_jax.model.reflectance import Material
from sfs_jax.model.render import SceneParams, render

H, W = 24, 28


@pytest.fixture(autouse=True)
def x64():
    with jax.enable_x64(True):
        yield


def angular_error_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(np.asarray(a) * np.asarray(b), -1), -1.0, 1.0)))


def sphere_normals():
    """Analytic unit normals of a sphere seen orthographically, facing the camera (n_z < 0)."""
    v, u = np.mgrid[0:H, 0:W]
    x, y = (u - (W - 1) / 2) / 11.0, (v - (H - 1) / 2) / 11.0
    mask = x**2 + y**2 < 0.95
    nz = -np.sqrt(np.clip(1 - x**2 - y**2, 0, None))
    n = np.where(mask[..., None], np.stack([x, y, nz], -1), [0.0, 0.0, -1.0])
    return n / np.linalg.norm(n, axis=-1, keepdims=True), mask


def ring_directions(k=8, tilt=0.6):
    th = np.linspace(0, 2 * np.pi, k, endpoint=False)
    d = np.stack([np.sin(tilt) * np.cos(th), np.sin(tilt) * np.sin(th), -np.cos(tilt) * np.ones(k)], -1)
    return d


def lambert(normals, albedo, dirs, intensities=None):
    """I_k = e_k · a · max(n·l_k, 0), written out with NumPy (not the package's renderer)."""
    s = np.maximum(np.einsum("hwi,ki->khw", normals, dirs), 0.0)
    e = np.ones(len(dirs)) if intensities is None else intensities
    if albedo.ndim == 3:
        return s[..., None] * albedo[None] * np.reshape(e, (len(dirs), 1, 1, -1))
    return s * albedo[None] * e[:, None, None]


def albedo_map(channels=None):
    v, u = np.mgrid[0:H, 0:W]
    a = 0.4 + 0.3 * np.sin(u / 4.0) * np.cos(v / 5.0)
    return a if channels is None else np.stack([a * (0.8 + 0.2 * c) for c in range(channels)], -1)


# --------------------------------------------------------------------------- Woodham


def test_woodham_recovers_normals_and_albedo_with_invalid_observations():
    n, mask = sphere_normals()
    dirs = ring_directions(8)
    alb = albedo_map()
    images = lambert(n, alb, dirs)
    rng = np.random.default_rng(0)
    attached = np.einsum("hwi,ki->khw", n, dirs) > 0
    # drop 15 % of the observations (as if saturated), and keep the attached shadows out
    valid = attached & (rng.random(images.shape) > 0.15)
    images = np.where(valid, images, 5.0)  # the dropped values must not matter
    normals, albedo, solved = woodham(images, dirs, mask, valid, return_flags=True)
    ok = mask & (valid.sum(0) >= 3)
    assert ok.sum() > 0.9 * mask.sum()
    np.testing.assert_array_equal(solved, ok)
    assert angular_error_deg(normals, n)[ok].max() < 1e-3
    np.testing.assert_allclose(np.asarray(albedo)[ok], alb[ok], rtol=1e-10)


def test_woodham_colour_with_light_intensities():
    """RGB: normals from the channel mean, albedo per channel; images divided by e_kc."""
    n, mask = sphere_normals()
    dirs = ring_directions(6)
    alb = albedo_map(3)
    e = 1.0 + np.random.default_rng(1).random((6, 3))
    images = lambert(n, alb, dirs, e)
    valid = np.einsum("hwi,ki->khw", n, dirs) > 0
    normals, albedo, solved = woodham(images, dirs, mask, valid, intensities=e, return_flags=True)
    assert albedo.shape == (H, W, 3)
    assert angular_error_deg(normals, n)[solved].max() < 1e-3
    np.testing.assert_allclose(np.asarray(albedo)[solved], alb[solved], rtol=1e-10)
    assert np.all(np.asarray(albedo)[~mask] == 0)


def test_woodham_per_pixel_rows_equal_the_directional_solve():
    n, mask = sphere_normals()
    dirs = ring_directions(5)
    images = lambert(n, albedo_map(), dirs)
    per_pixel = np.broadcast_to(dirs[:, None, None, :], (5, H, W, 3))
    a = woodham(images, dirs, mask)
    b = woodham(images, per_pixel, mask)
    np.testing.assert_allclose(a[0], b[0], atol=1e-12)
    np.testing.assert_allclose(a[1], b[1], atol=1e-12)


def test_woodham_falls_back_with_fewer_than_three_observations():
    n, mask = sphere_normals()
    dirs = ring_directions(4)
    images = lambert(n, albedo_map(), dirs)
    valid = np.ones(images.shape, bool)
    valid[2:, 12, 14] = False  # two observations left
    valid[:, 12, 15] = False  # none left
    normals, albedo, solved = woodham(images, dirs, mask, valid, return_flags=True)
    assert not solved[12, 14] and not solved[12, 15] and solved[12, 13]
    np.testing.assert_array_equal(normals[12, 14], [0.0, 0.0, -1.0])
    assert albedo[12, 15] == 0.0 and np.isfinite(albedo[12, 14])
    assert np.isfinite(normals).all() and np.isfinite(albedo).all()


def test_woodham_flags_coplanar_lights():
    """Three lights in one plane through the origin do not determine G: fall back, no NaN."""
    n, mask = sphere_normals()
    dirs = np.array([[1.0, 0.0, -1.0], [-1.0, 0.0, -1.0], [0.0, 0.0, -1.0]]) / np.array([[2**0.5], [2**0.5], [1.0]])
    images = lambert(n, albedo_map(), dirs)
    normals, albedo, solved = woodham(images, dirs, mask, return_flags=True)
    assert not np.asarray(solved).any()
    assert np.isfinite(normals).all() and np.isfinite(albedo).all()


def test_woodham_jits():
    n, mask = sphere_normals()
    dirs = ring_directions(6)
    images = lambert(n, albedo_map(), dirs)
    a = woodham(images, dirs, mask)
    b = jax.jit(woodham)(images, dirs, mask)
    np.testing.assert_allclose(a[0], b[0], atol=1e-12)


def test_check_grads_woodham():
    """Normals and albedo are smooth in the images and the light directions (orders 1, 2)."""
    n, mask = sphere_normals()
    sl = (slice(10, 13), slice(12, 15))
    n, mask = n[sl], mask[sl]
    dirs = ring_directions(5)
    s = np.einsum("hwi,ki->khw", n, dirs)
    images = 0.5 * s

    def solve(images, dirs):
        normals, albedo = woodham(images, dirs, mask)
        return jnp.concatenate([normals.ravel(), albedo.ravel()])

    check_grads(jax.jit(solve), (images, dirs), order=2, modes=("fwd", "rev"))


def test_woodham_gradients_finite_at_the_fallback():
    """A pixel with no valid observation is the kink: value and gradient stay finite there."""
    n, mask = sphere_normals()
    dirs = ring_directions(4)
    images = lambert(n, albedo_map(), dirs)
    valid = np.ones(images.shape, bool)
    valid[:, 12, 14] = False
    valid[1:, 12, 13] = False

    def total(images, dirs):
        normals, albedo = woodham(images, dirs, mask, valid)
        return jnp.sum(normals) + jnp.sum(albedo)

    g = jax.jit(jax.grad(total, argnums=(0, 1)))(images, dirs)
    assert all(np.isfinite(x).all() for x in g)


def test_woodham_bad_input():
    n, mask = sphere_normals()
    dirs = ring_directions(4)
    images = lambert(n, albedo_map(), dirs)
    with pytest.raises(ValueError, match="light_dirs"):
        woodham(images, dirs[:3], mask)
    with pytest.raises(ValueError, match="mask"):
        woodham(images, dirs, mask[:-1])
    with pytest.raises(ValueError, match="valid"):
        woodham(images, dirs, mask, valid=np.ones((4, H, W - 1), bool))
    with pytest.raises(ValueError, match="at least 3"):
        woodham(images[:2], dirs[:2], mask)
    with pytest.raises(ValueError, match="images"):
        woodham(images[0], dirs, mask)


# --------------------------------------------------------------------------- near lights


def point_lit_sphere(falloff=False, size=40):
    """A sphere (radius 45 at 150 along the axis) under a ring of 6 near point lights,
    rendered with the package's renderer; the truth is the renderer's own normals."""
    cam = PinholeCamera(50.0, 50.0, (size - 1) / 2, (size - 1) / 2)
    d = np.asarray(cam.rays(size, size))
    c, r = np.array([0.0, 0.0, 150.0]), 45.0
    b, a = d @ c, (d * d).sum(-1)
    disc = b * b - a * (c @ c - r * r)
    mask = disc > 0.02 * b * b  # keep away from the limb
    depth = np.where(mask, (b - np.sqrt(np.maximum(disc, 0))) / a, 150.0)
    pos = [(60 * np.cos(t), 60 * np.sin(t), 0.0) for t in np.linspace(0, 2 * np.pi, 6, endpoint=False)]
    fo = (lambda p: PowerFalloff(c - np.array(p), exponent=2.0)) if falloff else (lambda p: None)
    lights = stack([PointLight(p, 150.0**2, falloff=fo(p)) for p in pos])
    u, v = np.meshgrid(np.arange(size), np.arange(size))
    albedo = 0.5 + 0.3 * np.sin(u / 5.0)
    params = SceneParams(jnp.asarray(depth), Material(albedo), lights, jnp.ones(6))
    images = render(params, cam, jnp.asarray(mask))
    normals = np.asarray(normals_from_depth(cam, jnp.asarray(depth), jnp.asarray(mask)))
    return images, lights, cam, mask, depth, normals, albedo


@pytest.mark.parametrize("falloff", [False, True], ids=["isotropic", "spot"])
def test_near_light_ps_on_a_point_lit_sphere(falloff):
    """Measured (40², 6 lights), mean angular error after 1 / 2 / 3 iterations from the
    constant depth: 0.79° / 0.023° / 0.0065° (isotropic), 0.98° / 0.034° / 0.0079° (spot,
    exponent 2); albedo 5e-4 relative, depth MAE 0.028.  The floor is the integrator's own
    discretisation error plus the median scale anchor."""
    images, lights, cam, mask, depth, normals, albedo = point_lit_sphere(falloff)
    valid = np.asarray(images) > 0
    z0 = np.median(depth[mask])  # the known working distance fixes the scale
    errs = []
    for iterations in (1, 3):
        n, a, z = near_light_ps(images, lights, cam, mask, z0, iterations=iterations, valid=valid)
        errs.append(angular_error_deg(n, normals)[mask].mean())
    assert errs[1] < 0.05 < errs[0]
    assert np.abs(np.asarray(a)[mask] / albedo[mask] - 1).mean() < 2e-3
    assert np.abs(np.asarray(z) - depth)[mask].mean() < 0.05  # scene units, depth ≈ 110–150
    assert errs[0] < 2.0  # one solve at the constant depth is already a fair initialisation


def test_near_light_ps_bad_input():
    images, lights, cam, mask, depth, _, _ = point_lit_sphere(size=16)
    with pytest.raises(ValueError, match="lights"):
        near_light_ps(images[:5], lights, cam, mask, 130.0)
    with pytest.raises(ValueError, match="depth_init"):
        near_light_ps(images, lights, cam, mask, -1.0)
    with pytest.raises(ValueError, match="iterations"):
        near_light_ps(images, lights, cam, mask, 130.0, iterations=0)
