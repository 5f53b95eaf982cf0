"""The public API: the names ``import sfs_jax`` gives, the array call ``sfs_jax.fit`` and its
checks at the door, and its docstring example (run as a doctest)."""

import doctest
import subprocess
import sys

import numpy as np
import pytest

import sfs_jax
import sfs_jax.api
from sfs_jax.config import ConfigError
from sfs_jax.scene import DataError, Scene
from sfs_jax.synthetic import make_scene


def test_the_public_names_resolve_and_import_sfs_jax_loads_no_jax():
    for name in sfs_jax.__all__:
        assert getattr(sfs_jax, name) is not None, name
    assert callable(sfs_jax.fit) and callable(sfs_jax.fit_scene) and callable(sfs_jax.load_scene)
    assert callable(sfs_jax.load_config) and isinstance(sfs_jax.Config, type)
    with pytest.raises(AttributeError, match="no attribute 'nonesuch'"):
        sfs_jax.nonesuch  # noqa: B018
    # a fresh interpreter: the package's import alone does not load JAX (the CLI's --help)
    out = subprocess.run(
        [sys.executable, "-c", "import sys, sfs_jax; print('jax' in sys.modules)"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert out.stdout.strip() == "False"


def test_the_docstring_example_runs():
    result = doctest.testmod(sfs_jax.api, verbose=False)
    assert result.attempted >= 4 and result.failed == 0, result


@pytest.fixture(scope="module")
def tiny():
    return make_scene(size=16, num_lights=4)


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(lights=np.zeros((3, 3))), "4 images but 3 lights"),
        (dict(lights=np.zeros((4, 2))), r"\(K, 3\) array"),
        (dict(lights="left"), r"\(K, 3\) array"),
        (dict(lights=np.zeros((4, 3))), "has zero length"),
        (dict(lights=np.full((4, 3), np.nan)), "NaN or Inf"),
        (dict(light_kind="area"), "light kind 'area'"),
        (dict(intensity=-1.0), "intensities must be finite and > 0"),
        (dict(camera="pinhole"), "camera must be a PinholeCamera"),
        (dict(mask=np.ones((8, 8), bool)), "mask shape"),
        (dict(mask=np.full((16, 16), 2)), "mask must be boolean"),
        (dict(images=np.ones((4, 16))), r"images must be \(K, H, W\)"),
    ],
)
def test_bad_arrays_are_refused_at_the_door_in_one_line(tiny, change, message):
    args = dict(images=tiny.images, mask=tiny.mask, lights=np.ones((4, 3)), camera=None)
    args.update(change)
    images = args.pop("images")
    with pytest.raises(DataError, match=message) as err:
        sfs_jax.fit(images, **args)
    assert "\n" not in str(err.value)


def test_point_lights_need_a_camera_and_unknown_keywords_are_config_errors(tiny):
    pos = np.asarray(tiny.lights.position)
    with pytest.raises(DataError, match="point lights need a pinhole camera"):
        sfs_jax.fit(tiny.images, tiny.mask, lights=pos, light_kind="point")
    with pytest.raises(ConfigError, match="unknown keyword 'fits'"):
        sfs_jax.fit(tiny.images, tiny.mask, lights=pos, light_kind="point", camera=tiny.camera, fits={})
    with pytest.raises(ConfigError, match="max_step"):
        sfs_jax.fit(tiny.images, tiny.mask, lights=pos, light_kind="point", camera=tiny.camera, fit={"max_step": 3})
    with pytest.raises(DataError, match="takes arrays"):
        sfs_jax.fit(tiny, lights=pos)


def test_a_scene_with_an_array_of_lights_is_refused_with_the_fix(tiny):
    scene = Scene(images=tiny.images, mask=tiny.mask, camera=tiny.camera, lights=np.asarray(tiny.lights.position))
    with pytest.raises(DataError, match=r"Scene.lights must be one light object.*sfs_jax.fit\(images, mask, lights="):
        scene.validate()


def test_the_array_call_is_fit_scene_on_the_same_inputs(tiny):
    fit = {"max_steps": 5, "init_depth": 5.0}
    a = sfs_jax.fit(
        tiny.images,
        tiny.mask,
        lights=np.asarray(tiny.lights.position),
        light_kind="point",
        camera=tiny.camera,
        intensity=np.asarray(tiny.lights.intensity),
        fit=fit,
    )
    b = sfs_jax.fit_scene(tiny.inputs(), sfs_jax.config_from_dict({"fit": fit}), log=None)
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.albedo, b.albedo)
