"""One-bounce interreflection (sfs_jax.model.interreflection): derivatives, coincident patches,
what a plane and a groove exchange, and the global light of a path-traced Mitsuba scene."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import shared_data_dir
from jax.test_util import check_grads

from sfs_jax.config import config_from_dict
from sfs_jax.errors import InputError
from sfs_jax.fitting import fit_scene
from sfs_jax.fitting.global_light import predicted_global_light, without_global_light
from sfs_jax.io.mitsuba import load_mitsuba
from sfs_jax.model.camera import PinholeCamera, backproject
from sfs_jax.model.geometry import normals_from_depth
from sfs_jax.model.interreflection import interreflection_from_depth, one_bounce, patch_areas, window_offsets
from sfs_jax.model.render import SceneParams, render
from sfs_jax.synthetic import make_scene

H = W = 10
CAM = PinholeCamera(40.0, 40.0, 4.5, 4.5)
V, U = np.mgrid[0:H, 0:W]
FULL = np.ones((H, W), bool)


@pytest.fixture(autouse=True)
def x64():
    with jax.enable_x64(True):
        yield


def groove_depth(slope=0.25):
    """A V-groove along v: two planes that face each other (deepest at the centre column)."""
    return 4.0 + slope * (4.5 - np.abs(U - 4.5)) / 40.0 * 4.0


def dent_depth(amp=0.3):
    """A smooth dent (its centre farther from the camera): every pair's cosines are generic."""
    return 4.0 + amp * np.exp(-((U - 4.3) ** 2 + (V - 4.6) ** 2) / 8.0)


def radiance(k=2):
    rng = np.random.default_rng(0)
    return jnp.asarray(0.5 + rng.random((k, H, W)))


def test_a_plane_sends_itself_no_light():
    """Coplanar patches: n·ω = 0 for every pair, so G = 0 (to round-off)."""
    z = jnp.full((H, W), 4.0)
    G = interreflection_from_depth(CAM, z, FULL, 0.8, radiance(), radius=4)
    assert float(jnp.max(jnp.abs(G))) < 1e-12


def test_a_groove_lights_itself_linearly_in_light_and_albedo():
    """The two faces of a groove see each other: G > 0 inside, largest near the fold, and linear
    in the direct light and the albedo."""
    z = jnp.asarray(groove_depth())
    L = radiance()
    G = np.asarray(interreflection_from_depth(CAM, z, FULL, 0.8, L, radius=4))
    assert np.all(np.isfinite(G)) and G[:, :, 2:8].min() > 0
    G2 = np.asarray(interreflection_from_depth(CAM, z, FULL, 0.4, 2 * L, radius=4))
    np.testing.assert_allclose(G2, G, rtol=1e-12)
    assert G[:, 5, 4:6].mean() > G[:, 5, [1, 8]].mean()  # the fold sees more of the other face
    # two bounces add a positive second bounce
    G_2 = np.asarray(interreflection_from_depth(CAM, z, FULL, 0.8, L, radius=4, bounces=2))
    assert np.all(G_2 >= G) and G_2.sum() > G.sum()


def _masked_corners():
    mask = FULL.copy()
    mask[0, :3] = False
    mask[6:, 7:] = False
    return mask


@pytest.mark.parametrize("surface", ["dent", "groove", "steep groove", "dent beside depth-0 pixels"])
def test_check_grads_through_depth_albedo_and_light(surface):
    """On a smooth dent, on a groove (its coplanar pairs sit on the kinks of max(n·ω, 0) with
    both cosines 0, so the product's derivative is 0 from either side, and pairs across the
    fold), two bounces, and next to masked-out pixels whose depth is 0 (their points at the
    camera centre)."""
    mask = _masked_corners() if "depth-0" in surface else FULL
    z0 = {"dent": dent_depth(), "groove": groove_depth(), "steep groove": groove_depth(1.0)}.get(
        surface, np.where(mask, dent_depth(), 0.0)
    )
    alb = jnp.full((H, W), 0.7)
    L = radiance()

    def f(z, a, light):
        G = interreflection_from_depth(CAM, z, mask, a, light, radius=3, samples=2, bounces=2)
        return jnp.sum(G**2)

    z0 = jnp.asarray(z0)
    assert np.all(np.isfinite(np.asarray(jax.grad(f)(z0, alb, L))))
    check_grads(f, (z0, alb, L), order=1, modes=("rev",), eps=1e-6, atol=1e-6, rtol=1e-4)


def test_coincident_patches_are_finite_and_differentiable():
    """Two patches at the same point (r = 0): the blurred form factor is smooth there
    (check_grads); depth-0 pixels outside the mask (their points all at the camera centre) give
    no NaN in the light or its gradient."""
    z = jnp.asarray(dent_depth())
    normals = normals_from_depth(CAM, z, FULL)
    areas = patch_areas(CAM, z, normals)
    L = radiance()
    points = backproject(CAM, z)
    points = points.at[5, 5].set(points[5, 4])  # two patches at one point

    def f(p, mask=FULL):
        return jnp.sum(one_bounce(p, normals, areas, 0.8, L, mask, radius=2, samples=1))

    check_grads(f, (points,), order=1, modes=("rev",), eps=1e-7, atol=1e-5, rtol=1e-4)
    mask = FULL.copy()
    mask[0, :3] = False
    value, grad = jax.value_and_grad(f)(backproject(CAM, jnp.where(mask, z, 0.0)), mask)
    assert np.isfinite(value) and np.all(np.isfinite(grad))


def test_global_light_is_taken_off_the_images_channel_by_channel():
    """Colour images: the term of each channel, lit by that channel's direct light."""
    scene = make_scene(scene="heightfield", size=12, num_lights=2)
    depth, mask = scene.truth.depth, scene.mask
    direct = np.stack([np.asarray(scene.images), 0.5 * np.asarray(scene.images)], -1)
    glob = predicted_global_light(scene, depth, np.full(depth.shape + (2,), 0.8), direct, radius=4, bounces=1)
    assert glob.shape == direct.shape and glob[:, mask].max() > 0
    np.testing.assert_allclose(glob[..., 1], 0.5 * glob[..., 0], rtol=1e-5, atol=1e-12)
    grey = predicted_global_light(scene, depth, 0.8 * np.ones(depth.shape), direct[..., 0], radius=4, bounces=1)
    np.testing.assert_allclose(grey, glob[..., 0], rtol=1e-5, atol=1e-12)
    less = without_global_light(scene, grey)
    np.testing.assert_allclose(np.asarray(less.images), np.asarray(scene.images) - grey, rtol=1e-6)


@pytest.mark.slow
def test_fit_with_one_bounce_runs_its_rounds():
    """model.interreflection: one_bounce refits after subtracting the predicted global light and
    records each round; the start it reports (the working distance) is the first fit's."""
    cfg = config_from_dict(
        {
            "data": {"scene": "heightfield", "size": 16, "num_lights": 4},
            "model": {"interreflection": "one_bounce", "interreflection_radius": 3, "interreflection_rounds": 1},
            "fit": {"max_steps": 4, "multigrid": 0, "baseline_iterations": 1},
            "loss": {"data": "l2"},
        }
    )
    scene = make_scene(scene="heightfield", size=16, num_lights=4)
    res = fit_scene(scene, cfg, log=None)
    rounds = res.init["interreflection"]["rounds"]
    assert len(rounds) == 1 and 0.0 < rounds[0]["global_share"] < 0.5
    assert np.isfinite(res.metrics["mean_angular_error_deg"])
    direct = fit_scene(
        scene, cfg.model_copy(update={"model": cfg.model.model_copy(update={"interreflection": "none"})}), log=None
    )
    assert res.init["working_distance"]["source"] == "estimated"
    assert res.init["working_distance"]["value"] == direct.init["working_distance"]["value"]


@pytest.mark.slow
def test_auto_refits_for_the_global_light_only_where_it_pays():
    """model.interreflection: auto on a 24² heightfield (2.7 % predicted global light), rendered
    with direct light only and with this term's global light of its true depth added: the
    direct render keeps the direct fit (the refit's direct + global light misfits the images),
    the lit one keeps the refit, and each says why."""
    scene = make_scene(scene="heightfield", size=24, num_lights=4)
    truth = scene.truth
    G = interreflection_from_depth(
        scene.camera, jnp.asarray(truth.depth), jnp.asarray(scene.mask), jnp.asarray(truth.albedo),
        jnp.asarray(scene.images), radius=6, bounces=2,
    )  # fmt: skip
    lit = dataclasses.replace(scene, images=(np.asarray(scene.images) + np.asarray(G)).astype(np.float32))
    cfg = config_from_dict(
        {
            "data": {"scene": "heightfield", "size": 24, "num_lights": 4},
            "model": {"interreflection": "auto", "interreflection_radius": 6, "interreflection_rounds": 1},
            "fit": {"max_steps": 10},
        }
    )
    chosen = {}
    for name, sc in (("direct", scene), ("lit", lit)):
        res = fit_scene(sc, cfg, log=None)
        info = res.init["interreflection"]
        assert info["global_share"] > 0.01 and len(info["rounds"]) == 1
        assert res.model["interreflection"] == info["chosen"] and "image RMSE" in info["note"]
        chosen[name] = (info["chosen"], info["direct_rmse"], info["global_rmse"])
    assert chosen["direct"][0] == "none" and chosen["direct"][2] > chosen["direct"][1]
    assert chosen["lit"][0] == "one_bounce" and chosen["lit"][2] < 0.95 * chosen["lit"][1]


def test_bad_input_raises():
    with pytest.raises(InputError, match="radius"):
        window_offsets(0)
    with pytest.raises(InputError, match="bounces"):
        interreflection_from_depth(CAM, jnp.full((H, W), 4.0), FULL, 0.8, radiance(), bounces=0)


# Forward-model check against Mitsuba's path tracer (16 bounces): the global light
# images.npy - images_direct.npy against this term of the true depth and albedo, lit by the
# package's own direct render of them.  Measured relative L2 (whole mask): radius 64 px,
# 2 bounces 0.219 (3 bounces 0.204; 1 bounce 0.332; radius 16 0.735).  Bound: 0.219 + 10 %.
GLOBAL_LIGHT_BOUND = 0.24


@pytest.mark.slow
@pytest.mark.shared_data
def test_global_light_of_the_mitsuba_heightfield():
    folder = shared_data_dir("mitsuba_dev", "heightfield_interreflection")
    scene = load_mitsuba(folder)
    truth, mask = scene.truth, jnp.asarray(scene.mask)
    k = scene.images.shape[0]
    direct = render(
        SceneParams(jnp.asarray(truth.depth), truth.material, scene.lights, jnp.ones(k)), scene.camera, mask
    )
    measured = np.load(folder / "images.npy") - np.load(folder / "images_direct.npy")
    G = np.asarray(
        interreflection_from_depth(
            scene.camera, jnp.asarray(truth.depth), mask, jnp.asarray(truth.albedo), direct, radius=64, bounces=2
        )
    )
    m = np.asarray(scene.mask)
    rel = np.linalg.norm((G - measured)[:, m]) / np.linalg.norm(measured[:, m])
    print(f"global light: relative L2 {rel:.3f}")
    assert rel < GLOBAL_LIGHT_BOUND
