"""The renderer: shapes, dtypes, jit/vmap, analytic images, visibility, gradients, bad input."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from sfs_jax.model.camera import OrthographicCamera, PinholeCamera, backproject
from sfs_jax.model.lights import DirectionalLight, PointLight, stack
from sfs_jax.model.reflectance import Material
from sfs_jax.model.render import (
    SceneParams,
    checked_render,
    render,
    render_terms,
    validate_params,
)

LIGHT_POSITIONS = [(0.6, 0.0, 0.1), (-0.4, 0.5, 0.0), (0.1, -0.6, 0.2), (-0.5, -0.4, -0.1)]


def make_scene(h=12, w=12, k=3, lobe="blinn_phong", colour=False):
    """A smooth bump about 2 units from a camera of focal length 20 px, lit by k point lights
    near the camera; a mask with a small hole."""
    cam = PinholeCamera(20.0, 21.0, (w - 1) / 2, (h - 1) / 2)
    v, u = np.mgrid[0:h, 0:w].astype(float)
    depth = 2.0 - 0.15 * np.exp(-((u - w / 2) ** 2 + (v - h / 2) ** 2) / (0.1 * h * w)) + 0.01 * u
    rng = np.random.default_rng(0)
    albedo = rng.uniform(0.3, 0.9, (h, w, 3) if colour else (h, w))
    lights = stack([PointLight(p, intensity=1.0 + 0.2 * i) for i, p in enumerate(LIGHT_POSITIONS[:k])])
    material = Material(albedo, specular=0.3, shininess=8.0, ambient=0.01, lobe=lobe)
    params = SceneParams(jnp.asarray(depth), material, lights, jnp.linspace(0.9, 1.1, k))
    mask = np.ones((h, w), bool)
    mask[4:6, 7:9] = False
    return params, cam, jnp.asarray(mask)


@pytest.mark.parametrize("colour", [False, True])
def test_shapes_grey_and_colour(colour):
    params, cam, mask = make_scene(colour=colour)
    images = render(params, cam, mask)
    assert images.shape == ((3, 12, 12, 3) if colour else (3, 12, 12))
    assert images.dtype == jnp.float32  # float32 by default
    assert bool(jnp.all(jnp.isfinite(images)))
    assert bool(jnp.all(images[:, ~np.asarray(mask)] == 0))
    assert bool(jnp.all(images[:, np.asarray(mask)] > 0))


def test_render_terms(x64):
    params, cam, mask = make_scene(k=2)
    terms = eqx.filter_jit(render_terms)(params, cam, mask)
    assert set(terms) >= {"images", "points", "normals", "irradiance", "attached"}
    assert terms["points"].shape == (12, 12, 3) and terms["normals"].shape == (12, 12, 3)
    assert terms["irradiance"].shape == terms["attached"].shape == (2, 12, 12)
    np.testing.assert_allclose(terms["points"], backproject(cam, params.depth))
    np.testing.assert_allclose(terms["images"], render(params, cam, mask), rtol=1e-14)
    assert bool(jnp.all(terms["attached"] == ((terms["irradiance"] > 0) & mask[None])))
    assert bool(jnp.all(jnp.sum(terms["normals"] * terms["points"], -1) < 0))


def test_lambertian_plane_matches_the_closed_form(x64):
    """A tilted plane (exact normals; docs/model.md, Depth to normals) under a point and a directional light:
    Î = g·a·I0·(N·l)/r² and g·a·E0·(N·l) per pixel."""
    h, w = 10, 14
    cam = PinholeCamera(16.0, 16.0, 6.5, 4.5)
    N = np.array([0.3, -0.2, -0.93])
    N /= np.linalg.norm(N)
    d = np.asarray(cam.rays(h, w))
    z = -2.0 / (d @ N)
    X = z[..., None] * d
    P = np.array([0.3, 0.2, -0.5])
    L = np.array([0.2, 0.1, -1.0]) / np.linalg.norm([0.2, 0.1, -1.0])
    mat = Material(0.7)
    point = SceneParams(jnp.asarray(z), mat, stack([PointLight(P, 2.0)]), jnp.array([1.5]))
    direc = SceneParams(jnp.asarray(z), mat, stack([DirectionalLight(L, 3.0)]), jnp.array([0.5]))
    r = np.linalg.norm(P - X, axis=-1)
    cos = np.sum(N * (P - X), -1) / r
    assert cos.min() > 0
    np.testing.assert_allclose(render(point, cam)[0], 1.5 * 0.7 * 2.0 * cos / r**2, rtol=1e-12)
    np.testing.assert_allclose(render(direc, cam)[0], 0.5 * 0.7 * 3.0 * (N @ L), rtol=1e-12)


def test_orthographic_camera_renders(x64):
    params, _, mask = make_scene(k=2)
    images = render(params, OrthographicCamera(0.01, 5.5, 5.5), mask)
    assert images.shape == (2, 12, 12) and bool(jnp.all(jnp.isfinite(images)))


def test_jit_and_vmap_over_depth_maps():
    params, cam, mask = make_scene(k=2)
    batch = params.depth[None] + jnp.linspace(-0.1, 0.1, 4)[:, None, None]

    def one(z):
        return render(eqx.tree_at(lambda p: p.depth, params, z), cam, mask)

    stacked = jax.jit(jax.vmap(one))(batch)
    assert stacked.shape == (4, 2, 12, 12)
    for i in range(4):
        np.testing.assert_allclose(stacked[i], one(batch[i]), rtol=1e-6, atol=1e-7)
    # the depth changes the images: the batch is not four copies of one image
    assert float(jnp.max(jnp.abs(stacked[0] - stacked[-1]))) > 1e-2
    # plain jax.jit of the (filter-jitted) renderer: params, camera and mask all traced
    np.testing.assert_allclose(jax.jit(render)(params, cam, mask), render(params, cam, mask), rtol=1e-6)


def test_float64_works(x64):
    params, cam, mask = make_scene()
    images = render(params, cam, mask)
    assert images.dtype == jnp.float64
    with jax.enable_x64(False):
        params32, cam32, mask32 = make_scene()
        images32 = render(params32, cam32, mask32)
    assert images32.dtype == jnp.float32
    np.testing.assert_allclose(images, images32, rtol=2e-5, atol=1e-6)


@pytest.mark.parametrize("colour", [False, True])
def test_visibility_zeroes_shadowed_pixels(x64, colour):
    params, cam, mask = make_scene(k=2, colour=colour)
    params = eqx.tree_at(lambda p: p.material.ambient, params, jnp.asarray(0.0))
    vis = np.ones((2, 12, 12))
    vis[0, :6] = 0.0  # image 0: top half in shadow
    vis[1, :, :3] = 0.5  # image 1: left strip half shadowed
    lit = render(params, cam, mask)
    shadowed = render(params, cam, mask, jnp.asarray(vis))
    assert bool(jnp.all(shadowed[0, :6] == 0)) and bool(jnp.all(lit[0, :6][np.asarray(mask)[:6]] > 0))
    np.testing.assert_allclose(shadowed[0, 6:], lit[0, 6:], rtol=1e-14)
    np.testing.assert_allclose(shadowed[1, :, :3], 0.5 * lit[1, :, :3], rtol=1e-14)
    np.testing.assert_allclose(shadowed[1, :, 3:], lit[1, :, 3:], rtol=1e-14)
    # with ambient light a shadowed pixel keeps g·b
    params = eqx.tree_at(lambda p: p.material.ambient, params, jnp.asarray(0.05))
    shadowed = render(params, cam, mask, jnp.asarray(vis))
    g0 = float(params.gain[0])
    np.testing.assert_allclose(shadowed[0, :6][np.asarray(mask)[:6]], g0 * 0.05, rtol=1e-14)


# ----------------------------------------------------------------------------- gradients

# Depth moves the normals on the scale of the pixel footprint z/f ≈ 0.1, and check_grads'
# random tangent over ~300 inputs has norm ≈ 17: its default step 1e-4 would leave a
# truncation error ~(2e-3/0.1)² ≈ 4e-4 > its float64 tolerance 1e-5; 1e-5 leaves ~4e-6.
EPS = 1e-5


def _renderer_of_parameters(lobe, colour=False):
    params, cam, mask = make_scene(k=3, lobe=lobe, colour=colour)
    terms = eqx.filter_jit(render_terms)(params, cam, mask)
    # away from the kinks: every pixel lit (n·l > 0) with n·h > 0, so finite differences see a
    # smooth function
    l = jax.vmap(lambda light: light.specular_source(terms["points"])[0])(params.lights)
    assert float(jnp.min(jnp.sum(terms["normals"] * l, -1))) > 0.05
    proj = jax.random.normal(jax.random.PRNGKey(7), terms["images"].shape)

    def f(depth, albedo, position, intensity, gain):
        p = eqx.tree_at(
            lambda p: (p.depth, p.material.albedo, p.lights.position, p.lights.intensity, p.gain),
            params,
            (depth, albedo, position, intensity, gain),
        )
        images = render(p, cam, mask)
        return jnp.sum(images), jnp.sum(proj * images)

    args = (params.depth, params.material.albedo, params.lights.position, params.lights.intensity, params.gain)
    return jax.jit(f), args


@pytest.mark.parametrize("lobe", ["none", "blinn_phong"])
def test_renderer_check_grads(x64, lobe):
    f, args = _renderer_of_parameters(lobe)
    check_grads(f, args, order=1, modes=("fwd", "rev"), eps=EPS)
    if lobe == "blinn_phong":  # second order once: the Blinn–Phong image contains the Lambert term
        check_grads(f, args, order=2, modes=("rev",), eps=EPS)


def test_renderer_check_grads_colour_phong(x64):
    f, args = _renderer_of_parameters("phong", colour=True)
    check_grads(f, args, order=1, modes=("fwd", "rev"), eps=EPS)


def test_renderer_gradients_finite_at_kinks(x64):
    """A light exactly in the surface's tangent plane at some pixels, a hole in the mask and
    zero depth outside it: the gradient w.r.t. every input is finite."""
    params, cam, mask = make_scene(k=2)
    params = eqx.tree_at(lambda p: p.depth, params, jnp.where(mask, params.depth, 0.0))
    X = backproject(cam, params.depth)[6, 6]
    n = render_terms(params, cam, mask)["normals"][6, 6]
    grazing = X + 0.5 * jnp.cross(n, jnp.array([1.0, 0.0, 0.0]))  # n·(P - X) = 0 at (6, 6)
    params = eqx.tree_at(lambda p: p.lights.position, params, params.lights.position.at[0].set(grazing))
    leaves, treedef = jax.tree.flatten(params)
    grads = jax.jit(jax.grad(lambda ps: jnp.sum(render(jax.tree.unflatten(treedef, ps), cam, mask) ** 2)))(leaves)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in grads)


# ----------------------------------------------------------------------------- bad input


def test_checked_render_accepts_good_input():
    params, cam, mask = make_scene()
    np.testing.assert_array_equal(checked_render(params, cam, mask), render(params, cam, mask))
    assert validate_params(params, cam, mask) is params


def _bad(**changes):
    params, cam, mask = make_scene(k=3)
    for where, value in changes.items():
        get = {
            "depth": lambda p: p.depth,
            "albedo": lambda p: p.material.albedo,
            "specular": lambda p: p.material.specular,
            "shininess": lambda p: p.material.shininess,
            "gain": lambda p: p.gain,
            "intensity": lambda p: p.lights.intensity,
        }[where]
        params = eqx.tree_at(get, params, value)
    return params, cam, mask


@pytest.mark.parametrize(
    "changes, match",
    [
        (dict(depth=jnp.ones((2, 12, 12))), r"params\.depth must be one \(H, W\) depth map.*vmap"),
        (dict(depth=jnp.ones(12)), r"params\.depth must be one \(H, W\)"),
        (dict(albedo=jnp.ones((12, 11))), r"params\.material\.albedo has shape \(12, 11\).*\(12, 12\)"),
        (dict(albedo=jnp.ones((11, 12, 3))), r"params\.material\.albedo has shape \(11, 12, 3\)"),
        (dict(specular=jnp.ones((6, 6))), r"params\.material\.specular has shape \(6, 6\)"),
        (dict(gain=jnp.ones(2)), r"params\.gain has shape \(2,\) but there are 3 lights"),
        (dict(gain=jnp.asarray(1.0)), r"params\.gain has shape \(\) but there are 3 lights"),
        (
            dict(depth=jnp.full((12, 12), 2.0).at[0, 0].set(jnp.nan)),
            r"params\.depth contains 1 non-finite.*outside the mask",
        ),
        (dict(albedo=jnp.full((12, 12), 0.5).at[3, 3].set(jnp.inf)), r"params\.material\.albedo contains 1 non-finite"),
        (dict(intensity=jnp.array([1.0, jnp.nan, 1.0])), r"params\.lights\.intensity contains 1 non-finite"),
        (dict(gain=jnp.array([1.0, 1.0, jnp.inf])), r"params\.gain contains 1 non-finite"),
        (dict(shininess=jnp.asarray(-2.0)), r"params\.material\.shininess must be >= 0"),
        (dict(shininess=jnp.ones(3)), r"params\.material\.shininess must be a scalar"),
        (
            dict(depth=jnp.full((12, 12), 2.0).at[2, 2].set(-1.0)),
            r"params\.depth has 1 pixel\(s\) with z <= 0 inside the mask",
        ),
    ],
)
def test_bad_input_names_the_problem(changes, match):
    params, cam, mask = _bad(**changes)
    with pytest.raises(ValueError, match=match):
        checked_render(params, cam, mask)


def test_bad_mask_visibility_and_rig():
    params, cam, mask = make_scene(k=3)
    with pytest.raises(ValueError, match=r"mask has shape \(12, 10\) but params\.depth is \(12, 12\)"):
        checked_render(params, cam, mask[:, :10])
    with pytest.raises(ValueError, match=r"visibility has shape \(2, 12, 12\), expected \(K, H, W\) = \(3, 12, 12\)"):
        checked_render(params, cam, mask, jnp.ones((2, 12, 12)))
    unstacked = eqx.tree_at(lambda p: p.lights, params, PointLight((0.0, 0.0, 0.0)))
    with pytest.raises(ValueError, match=r"params\.lights must be a rig of K lights.*sfs_jax\.lights\.stack"):
        checked_render(unstacked, cam, mask)
    # z <= 0 outside the mask is fine (no surface there), and orthographic depth may be negative
    params = eqx.tree_at(lambda p: p.depth, params, jnp.where(mask, params.depth, 0.0))
    checked_render(params, cam, mask)
    checked_render(eqx.tree_at(lambda p: p.depth, params, params.depth - 5.0), OrthographicCamera(0.01, 5.5, 5.5), mask)


def test_validate_params_inside_jit_checks_shapes_only():
    params, cam, mask = make_scene(k=3)

    @jax.jit
    def f(depth, gain):
        p = eqx.tree_at(lambda p: (p.depth, p.gain), params, (depth, gain))
        validate_params(p, cam, mask)  # values are traced: only the shapes can be checked
        return render(p, cam, mask)

    assert f(params.depth.at[0, 0].set(jnp.nan), params.gain).shape == (3, 12, 12)
    with pytest.raises(ValueError, match=r"params\.gain has shape \(2,\)"):
        f(params.depth, params.gain[:2])
