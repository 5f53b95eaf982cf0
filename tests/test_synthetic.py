"""The synthetic scene generator: analytic geometry, rigs, shadows, noise, determinism."""

from __future__ import annotations

import inspect
import typing

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.ndimage import binary_erosion

from sfs_jax import lights as L
from sfs_jax.config import SyntheticData, config_from_dict
from sfs_jax.model.camera import OrthographicCamera
from sfs_jax.model.geometry import normals_from_depth
from sfs_jax.synthetic import (
    ALBEDOS,
    GEOMETRIES,
    LIGHT_KINDS,
    NOISE_KINDS,
    OBJECT_DEPTH,
    REFLECTANCES,
    camera_rays,
    cast_shadows,
    default_camera,
    gaussian_heightfield,
    make_scene,
    plane_depth,
    ramp_with_step,
    ring_positions,
    ring_rig,
    sphere_depth,
    vase_depth,
    vase_profile,
)


def angle(a, b):
    """Angle (rad) between unit vectors, accurate near 0 (atan2 of |a×b| and a·b)."""
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, -1))


def fd_angle_error(camera, surf, erode=2):
    """Angles between the analytic normals and the normals of the depth map, inside the mask."""
    n = np.asarray(normals_from_depth(camera, jnp.asarray(surf.depth), jnp.asarray(surf.mask)))
    inner = binary_erosion(surf.mask, iterations=erode) if erode else surf.mask
    return angle(n, surf.normals), inner


# --------------------------------------------------------------------------- geometry


def test_sphere_depth_and_normals_are_exact(x64):
    """Points lie on the sphere, normals are (X - c)/R and face the camera; finite differences of
    the depth converge to the analytic normals: ≤ 1e-4 rad where the surface is within 45° of
    facing the camera (512², float64; central-difference error is O(h²))."""
    size = 512
    cam = default_camera(size)
    c = np.array([0.0, 0.0, OBJECT_DEPTH])
    s = sphere_depth(cam, size, size, c, 1.0)
    o, d = camera_rays(cam, size, size)
    X = s.depth[..., None] * d
    m = s.mask
    np.testing.assert_allclose(np.linalg.norm(X[m] - c, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(s.normals[m], X[m] - c, atol=1e-12)
    assert (np.sum(s.normals[m] * X[m], -1) < 0).all()
    err, inner = fd_angle_error(cam, s)
    facing = inner & (-s.normals[..., 2] > np.cos(np.radians(45)))
    print(f"sphere 512²: FD vs analytic normals max {err[facing].max():.2e} rad, median {np.median(err[facing]):.2e}")
    assert err[facing].max() <= 1e-4


@pytest.mark.parametrize("name", ["sphere", "heightfield", "vase"])
def test_finite_difference_normals_converge_to_the_analytic_ones(x64, name):
    """Halving the pixel size divides the median error by ~4 (second order): the analytic
    normals are the limit of the depth map's, so depth and normals describe one surface."""
    med = []
    for size in (64, 128):
        cam = default_camera(size)
        err, inner = fd_angle_error(cam, GEOMETRIES[name](cam, size, size))
        med.append(np.median(err[inner]))
    print(f"{name}: median FD error {med[0]:.2e} (64²) → {med[1]:.2e} (128²), ratio {med[0] / med[1]:.2f}")
    assert med[0] < 5e-3
    assert 3.0 < med[0] / med[1] < 5.0


def test_orthographic_sphere(x64):
    cam = OrthographicCamera(2.4 / 64, 31.5, 31.5)
    s = sphere_depth(cam, 64, 64)
    o, d = camera_rays(cam, 64, 64)
    X = o + s.depth[..., None] * d
    np.testing.assert_allclose(np.linalg.norm(X[s.mask] - [0, 0, OBJECT_DEPTH], axis=-1), 1.0, atol=1e-12)
    assert (s.normals[s.mask][:, 2] < 0).all()
    err, inner = fd_angle_error(cam, s)
    assert np.median(err[inner]) < 2e-3


def test_plane_normals_are_exact(x64):
    """A plane's depth-map normals equal its normal everywhere in the mask, borders included."""
    size = 64
    cam = default_camera(size)
    n = np.array([0.3, -0.2, -1.0]) / np.linalg.norm([0.3, -0.2, -1.0])
    s = plane_depth(cam, size, size, (0.0, 0.0, OBJECT_DEPTH), n)
    assert s.mask.all()
    np.testing.assert_allclose(s.normals[s.mask], np.broadcast_to(n, (size * size, 3)), atol=1e-15)
    err, _ = fd_angle_error(cam, s, erode=0)
    print(f"plane: FD vs analytic normals max {err[s.mask].max():.2e} rad")
    assert err[s.mask].max() <= 1e-4
    # a plane facing away from the camera is flipped to face it
    s2 = plane_depth(cam, size, size, (0.0, 0.0, OBJECT_DEPTH), -n)
    np.testing.assert_allclose(s2.normals, s.normals)


def test_heightfield_points_lie_on_the_surface(x64):
    bumps = np.array([[0.2, -0.1, 0.3, 0.25], [-0.4, 0.3, 0.2, -0.15]])
    cam = default_camera(48)
    s = gaussian_heightfield(cam, 48, 48, bumps=bumps)
    X = s.depth[..., None] * camera_rays(cam, 48, 48)[1]
    x, y = X[..., 0][s.mask], X[..., 1][s.mask]
    h = sum(a * np.exp(-((x - bx) ** 2 + (y - by) ** 2) / (2 * sg**2)) for bx, by, sg, a in bumps)
    np.testing.assert_allclose(X[..., 2][s.mask], OBJECT_DEPTH - h, atol=1e-10)
    assert (np.abs(x) <= 1).all() and (np.abs(y) <= 1).all()
    assert s.mask.sum() > 0.3 * 48 * 48


def test_vase_points_lie_on_the_surface(x64):
    cam = default_camera(48)
    s = vase_depth(cam, 48, 48)
    X = (s.depth[..., None] * camera_rays(cam, 48, 48)[1])[s.mask]
    rho, _ = vase_profile(X[:, 1] / 1.0)
    np.testing.assert_allclose(np.hypot(X[:, 0], X[:, 2] - OBJECT_DEPTH), rho, atol=1e-9)
    assert (np.sum(s.normals[s.mask] * X, -1) < 0).all()


def test_ramp_planes_and_seam(x64):
    cam = default_camera(32)
    s = ramp_with_step(cam, 32, 32, step=0.4)
    # the seam column (u = 15, left of the edge at 15.5) is out of the mask, nothing else
    assert (~s.mask).sum() == 32 and not s.mask[:, 15].any()
    X = s.depth[..., None] * camera_rays(cam, 32, 32)[1]
    n = s.normals[0, 0]
    off = np.sum((X - [0, 0, OBJECT_DEPTH]) * n, -1)
    np.testing.assert_allclose(off[:, :15], 0.0, atol=1e-12)
    np.testing.assert_allclose(off[:, 16:], -0.4 * n[2], atol=1e-12)  # the high plane is n·(0, 0, -0.4) off
    err, _ = fd_angle_error(cam, s, erode=0)
    assert err[s.mask].max() <= 1e-4


# --------------------------------------------------------------------------- scenes


@pytest.mark.parametrize("scene", list(GEOMETRIES))
def test_every_geometry_makes_a_valid_scene(scene):
    s = make_scene(scene, size=32, num_lights=3)
    assert s.images.shape == (3, 32, 32) and s.images.dtype == np.float32
    assert np.isfinite(s.images).all() and (s.images[:, s.mask] >= 0).all()
    assert (s.images[:, ~s.mask] == 0).all() and s.images.max() > 0.1
    assert s.truth.depth.shape == (32, 32) and (s.truth.depth[s.mask] > 0).all()
    np.testing.assert_allclose(np.linalg.norm(s.truth.normals[s.mask], axis=-1), 1.0, atol=1e-5)
    assert s.valid is None and s.truth.visibility is None
    assert s.meta["generator"] == "synthetic" and s.meta["scene"] == scene and s.meta["light"] == "point"
    s.validate()


@pytest.mark.parametrize("albedo", list(ALBEDOS))
@pytest.mark.parametrize("channels", [None, 3])
def test_albedo_maps(albedo, channels):
    s = make_scene("sphere", size=32, num_lights=2, albedo=albedo, channels=channels)
    shape = (32, 32) if channels is None else (32, 32, 3)
    assert s.truth.albedo.shape == shape and s.images.shape == (2,) + shape
    assert np.isfinite(s.images).all()
    assert 0 < s.truth.albedo.min() and s.truth.albedo.max() <= 1
    if albedo != "uniform":
        assert s.truth.albedo.std() > 0.05
    np.testing.assert_array_equal(np.asarray(s.truth.material.albedo), s.truth.albedo)
    s.validate()


def _has(name):
    return hasattr(L, name)


@pytest.mark.parametrize(
    "kind, radius",
    [
        ("point", 0.0),
        ("spot", 0.0),
        ("directional", 0.0),
        pytest.param(
            "sphere",
            1.0,
            marks=pytest.mark.skipif(not _has("SphereLight"), reason="lights.SphereLight not in this version"),
        ),
        pytest.param(
            "disc", 1.0, marks=pytest.mark.skipif(not _has("DiscLight"), reason="lights.DiscLight not in this version")
        ),
    ],
)
def test_every_rig_makes_finite_images(kind, radius):
    s = make_scene("sphere", size=32, num_lights=4, light_type=kind, light_radius=radius, shadows=True)
    assert s.images.shape == (4, 32, 32) and s.truth.visibility.shape == (4, 32, 32)
    assert np.isfinite(s.images).all() and s.images.max() > 0.1
    assert s.meta["light"] == kind and s.meta["light_radius"] == radius
    s.validate()


def test_ring_positions_geometry():
    target = np.array([0.0, 0.0, OBJECT_DEPTH])
    P = ring_positions(4, 5.0, 40.0, target)
    off = P - target
    np.testing.assert_allclose(np.linalg.norm(off, axis=-1), 5.0)
    np.testing.assert_allclose(np.degrees(np.arccos(-off[:, 2] / 5.0)), 40.0)
    assert off[0, 0] > 0 and abs(off[0, 1]) < 1e-12  # φ = 0: image right
    assert off[1, 1] < 0 and abs(off[1, 0]) < 1e-12  # φ = 90°: image up (y down)
    spot = ring_rig(4, kind="spot")
    axes = np.asarray(spot.falloff.axis)
    np.testing.assert_allclose(axes, -off / 5.0, atol=1e-6)  # aimed at the target
    np.testing.assert_allclose(np.asarray(spot.intensity), 25.0)


def test_lambertian_sphere_matches_the_analytic_shading():
    """Images rendered from the depth map equal a·max(n·l, 0) of the analytic normals under
    directional light, up to the finite-difference error of the normals."""
    s = make_scene("sphere", size=64, num_lights=4, light_type="directional")
    l = np.asarray(s.lights.direction)
    ref = 0.7 * np.maximum(np.einsum("hwc,kc->khw", s.truth.normals, l), 0)
    inner = binary_erosion(s.mask, iterations=2)
    err = np.abs(s.images - ref)[:, inner]
    print(f"directional sphere: max |rendered - analytic| = {err.max():.2e}")
    assert err.max() < 0.01 and np.median(err) < 1e-3


def test_specular_scene_has_highlights():
    lam = make_scene("sphere", size=32, num_lights=2)
    spec = make_scene("sphere", size=32, num_lights=2, reflectance="blinn_phong", specular=0.5, shininess=30.0)
    assert spec.truth.material.lobe == "blinn_phong" and spec.meta["reflectance"] == "blinn_phong"
    assert (spec.images >= lam.images - 1e-6).all() and (spec.images - lam.images).max() > 0.1
    assert spec.truth.specular.shape == (32, 32)


# --------------------------------------------------------------------------- shadows


def _ramp_shadow_truth(cam, surf, P, edge, step, size):
    """Exact cast shadow on the low plane of :func:`ramp_with_step`: the segment to the light
    crosses the wall plane x = e·z (e the edge's normalised coordinate) behind the high plane,
    at a point in the camera's view."""
    X = surf.depth[..., None] * camera_rays(cam, size, size)[1]
    e = (edge - float(cam.cx)) / float(cam.fx)
    w = np.array([1.0, 0.0, -e])
    s = -(X @ w) / ((P - X) @ w)
    Q = X + s[..., None] * (P - X)
    n = surf.normals[0, 0]
    behind = (Q - [0.0, 0.0, OBJECT_DEPTH - step]) @ n < 0
    low = np.arange(size)[None, :] < edge
    # the depth map only knows occluders in view: the crossing must project into the image
    with np.errstate(divide="ignore", invalid="ignore"):  # pixels off the mask have X = 0
        v = float(cam.fy) * Q[..., 1] / Q[..., 2] + float(cam.cy)
    in_view = (v > -0.5) & (v < size - 0.5)
    return surf.mask & low & (s > 0) & (s < 1) & behind & in_view


def test_step_casts_the_shadow_geometry_predicts():
    size, step = 64, 0.4
    cam = default_camera(size)
    surf = ramp_with_step(cam, size, size, step=step)
    lights = ring_rig(8, kind="point")
    vis = cast_shadows(cam, surf.depth, surf.mask, lights)
    P = np.asarray(lights.position)
    edge = (size - 1) / 2
    for k in range(8):
        truth = _ramp_shadow_truth(cam, surf, P[k], edge, step, size)
        got = (vis[k] == 0) & surf.mask
        # the marching needs the ray to pass more than one pixel footprint under the raised plane,
        # so the shadow it finds is the true one thinned by at most 2 pixels at its boundary
        inside_2 = binary_erosion(truth, iterations=2)
        outside_1 = binary_erosion(~truth, iterations=1)
        assert not (got & outside_1).any(), f"light {k}: shadow where the geometry casts none"
        assert got[inside_2].all(), f"light {k}: {int((~got & inside_2).sum())} pixels deep in the shadow found lit"
        assert got.sum() >= 0.75 * truth.sum()
        if P[k, 0] > 0.5:  # lights on the raised side shade a band of the low side
            assert truth.sum() > 3 * size and got.sum() > 3 * size
        else:
            assert got.sum() == 0
    print("ramp: shadow pixels per light", [int(((vis[k] == 0) & surf.mask).sum()) for k in range(8)])


def test_sphere_casts_no_shadow_on_itself():
    """A convex object is only in attached shadow: lit wherever n·l > 0 (to the light's centre),
    and the marching does find the surface when the ray goes into the sphere (n·l < -0.3)."""
    size = 64
    cam = default_camera(size)
    surf = sphere_depth(cam, size, size)
    for kind in ("point", "directional"):
        lights = ring_rig(8, kind=kind, polar_deg=60.0)
        vis = cast_shadows(cam, surf.depth, surf.mask, lights)
        X = surf.depth[..., None] * camera_rays(cam, size, size)[1]
        if kind == "point":
            l = np.asarray(lights.position)[:, None, None] - X[None]
            l /= np.linalg.norm(l, axis=-1, keepdims=True)
        else:
            l = np.broadcast_to(np.asarray(lights.direction)[:, None, None], (8, size, size, 3))
        nl = np.sum(l * surf.normals[None], -1)
        m = np.broadcast_to(surf.mask, nl.shape)
        assert (vis[m & (nl > 0)] == 1).all()
        assert (vis[m & (nl < -0.3)] == 0).all()


def test_shadowed_scene_renders_black_in_shadow():
    s = make_scene("ramp", size=32, num_lights=8, shadows=True)
    lit = make_scene("ramp", size=32, num_lights=8, shadows=False)
    shadow = (s.truth.visibility == 0) & s.mask[None]
    assert shadow.sum() > 0
    assert (s.images[shadow] == 0).all()
    np.testing.assert_array_equal(s.images[~shadow], lit.images[~shadow])
    assert s.valid is None and s.meta["shadows"] is True


# --------------------------------------------------------------------------- noise, seeds


def test_same_seed_same_scene_other_seed_other_scene():
    kw = dict(scene="heightfield", size=32, num_lights=3, albedo="blobs", noise=0.02)
    a, b, c = make_scene(seed=3, **kw), make_scene(seed=3, **kw), make_scene(seed=4, **kw)
    for name in ("images", "depth", "albedo", "normals"):
        get = lambda s: getattr(s if name == "images" else s.truth, name)  # noqa: E731
        np.testing.assert_array_equal(get(a), get(b))
        assert not np.array_equal(get(a), get(c))


def test_gaussian_noise_statistics():
    clean = make_scene("sphere", size=64, num_lights=8)
    noisy = make_scene("sphere", size=64, num_lights=8, noise=0.02, noise_kind="gaussian")
    r = noisy.images.astype(np.float64) - clean.images
    sigma = 0.02 * clean.images.max()
    n = r.size
    print(f"gaussian noise: std/σM = {r.std() / sigma:.4f}, mean/σM = {r.mean() / sigma:.4f} over {n} values")
    assert abs(r.std() / sigma - 1) < 4 / np.sqrt(2 * n) + 1e-3
    assert abs(r.mean()) < 4 * sigma / np.sqrt(n)


def test_shot_noise_is_signal_dependent():
    clean = make_scene("sphere", size=64, num_lights=8)
    noisy = make_scene("sphere", size=64, num_lights=8, noise=0.02, noise_kind="shot")
    c = clean.images.astype(np.float64)
    r = noisy.images - c
    M = c.max()
    assert (r[c == 0] == 0).all()  # no signal, no shot noise
    bright = c > 0.05 * M
    z = r[bright] / (0.02 * np.sqrt(M * c[bright]))
    print(f"shot noise: normalised std {z.std():.4f}, mean {z.mean():.4f} over {z.size} values")
    assert abs(z.std() - 1) < 4 / np.sqrt(2 * z.size) + 2e-3
    assert abs(z.mean()) < 4 / np.sqrt(z.size)
    dim, lit = (c > 0.05 * M) & (c < 0.3 * M), c > 0.7 * M
    assert r[lit].std() > 1.5 * r[dim].std()


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "kw, word",
    [
        (dict(scene="cube"), "scene"),
        (dict(albedo="stripes"), "albedo"),
        (dict(reflectance="mirror"), "reflectance"),
        (dict(light_type="laser"), "light kind"),
        (dict(light_type="sphere", light_radius=0.0), "light_radius"),
        (dict(noise=-0.1), "noise"),
        (dict(noise_kind="salt"), "noise_kind"),
        (dict(size=2), "size"),
    ],
)
def test_bad_arguments_raise_value_error(kw, word):
    with pytest.raises(ValueError, match=word):
        make_scene(**{"size": 16, "num_lights": 2, **kw})


def test_ambient_offset_adds_to_every_object_pixel_shadowed_or_not():
    plain = make_scene(scene="sphere", size=16, num_lights=4, shadows=True)
    lit = make_scene(scene="sphere", size=16, num_lights=4, shadows=True, ambient=0.05)
    m = plain.mask
    np.testing.assert_allclose(lit.images[:, m] - plain.images[:, m], 0.05, atol=1e-6)
    assert lit.meta["ambient"] == 0.05


# --------------------------------------------------------------------------- one list of options


def test_make_scene_takes_exactly_the_synthetic_config_keys_with_their_defaults():
    """The config's ``data`` keys of format synthetic (less the keys every format takes) are
    make_scene's parameters (less camera and dtype), with the same defaults."""
    params = {k: p.default for k, p in inspect.signature(make_scene).parameters.items() if k not in ("camera", "dtype")}
    options = SyntheticData().scene_options()
    assert params == options


def test_synthetic_config_choices_are_the_generators():
    fields = SyntheticData.model_fields
    choices = lambda name: set(typing.get_args(fields[name].annotation))  # noqa: E731
    assert choices("scene") == set(GEOMETRIES)
    assert choices("albedo") == set(ALBEDOS)
    assert choices("light_type") == set(LIGHT_KINDS)
    assert choices("reflectance") == set(REFLECTANCES)
    assert choices("noise_kind") == set(NOISE_KINDS)


def test_load_scene_passes_every_synthetic_key_to_make_scene():
    from sfs_jax.io.load import load_scene

    keys = {
        "scene": "plane",
        "size": 16,
        "num_lights": 3,
        "light_type": "directional",
        "albedo": "checker",
        "ambient": 0.05,
        "reflectance": "blinn_phong",
        "specular": 0.3,
        "shininess": 12.0,
        "noise": 0.01,
        "noise_kind": "shot",
        "seed": 3,
        "channels": 2,
    }
    s = load_scene(config_from_dict({"data": keys}))
    want = make_scene(**keys)
    np.testing.assert_array_equal(s.images, want.images)
    assert s.meta == want.meta and s.meta["light"] == "directional" and s.meta["ambient"] == 0.05
