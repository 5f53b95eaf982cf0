"""Depth discontinuities (``model.discontinuities: detect``): a step between two planes is found
from the images at the start, no finite difference of the fit spans it, and the fit recovers
both planes' normals where the uncut stencil tilts them; ``discontinuities.png`` shows it."""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pytest

from sfs_jax.config import config_from_dict
from sfs_jax.errors import InputError
from sfs_jax.fitting import fit_scene
from sfs_jax.model.reflectance import Material
from sfs_jax.model.render import SceneParams, render
from sfs_jax.outputs import write_outputs
from sfs_jax.outputs.mesh import mesh_from_depth
from sfs_jax.scene import Scene, Truth
from sfs_jax.synthetic import default_camera, plane_depth, ring_rig

SIZE, EDGE = 32, 15


def step_scene() -> Scene:
    """A plane tilted 25° about the x axis, and right of column EDGE one tilted −10°, 1.0 nearer
    the camera at the centre: a step whose height changes along it, so the normals' slopes do
    not integrate across it (two parallel planes would show no step in their normals, and the
    normals show only how the step's height changes along it, not its offset).  The
    images are rendered with the step's pairs cut (the model the fit detects), lit by a ring of
    8 near point lights; the truth is for the metrics only."""
    cam = default_camera(SIZE)

    def tilted(deg):
        return np.array([0.0, np.sin(np.radians(deg)), -np.cos(np.radians(deg))])

    low = plane_depth(cam, SIZE, SIZE, (0.0, 0.0, 5.0), tilted(25.0))
    high = plane_depth(cam, SIZE, SIZE, (0.0, 0.0, 4.0), tilted(-10.0))
    right = np.arange(SIZE)[None, :] > EDGE
    depth = np.where(right, high.depth, low.depth)
    mask = low.mask & high.mask
    cuts = np.zeros((2, SIZE, SIZE), bool)
    cuts[0, :, EDGE] = True
    lights = ring_rig(8, distance=4.0, polar_deg=35.0)
    params = SceneParams(jnp.asarray(depth), Material(jnp.full((SIZE, SIZE), 0.7)), lights, jnp.ones(8))
    images = np.asarray(render(params, cam, jnp.asarray(mask), cuts=tuple(jnp.asarray(c) for c in cuts)))
    normals = np.where(mask[..., None], np.where(right[..., None], high.normals, low.normals), 0.0)
    truth = Truth(depth=depth, normals=normals, albedo=np.full((SIZE, SIZE), 0.7))
    return Scene(images.astype(np.float32), mask, cam, lights, name="step", truth=truth).validate()


def _fit(scene, discontinuities):
    cfg = config_from_dict(
        {"data": {"size": SIZE}, "model": {"discontinuities": discontinuities}, "loss": {"data": "l2"}}
    )
    return fit_scene(scene, cfg, log=None), cfg


@pytest.mark.slow
def test_a_detected_step_is_cut_and_fitted(tmp_path):
    scene = step_scene()
    plain, _ = _fit(scene, "none")
    cut, cfg = _fit(scene, "detect")
    assert plain.discontinuities is None and "discontinuities" not in plain.init
    # the cut lies on the step, along most of it (both pixels of each cut pair marked), and
    # nowhere else; where the step's height comes closest to 0 the normals leave it uncut
    at = cut.discontinuities
    on_step = np.zeros_like(at)
    on_step[:, EDGE : EDGE + 2] = True
    assert not (at & ~on_step).any()
    assert at[:, EDGE].mean() >= 0.5 and (at[:, EDGE] == at[:, EDGE + 1]).all()
    assert cut.init["discontinuities"]["cut_pairs_u"] == at[:, EDGE].sum()
    assert cut.init["discontinuities"]["cut_pairs_v"] == 0
    # the uncut stencil tilts the normals beside the step and spreads the step over the depth
    err = [r.metrics["mean_angular_error_deg"] for r in (plain, cut)]
    assert err[1] < 0.5 * err[0], err
    rel = [float(np.mean(np.abs(r.depth / scene.truth.depth - 1.0)[scene.mask])) for r in (plain, cut)]
    assert rel[1] < 0.5 * rel[0], rel
    out = write_outputs(cut, scene, cfg, tmp_path / "fit")
    assert (out / "discontinuities.png").is_file()
    report = json.loads((out / "report.json").read_text())
    assert report["start"]["discontinuities"]["cut_pairs_u"] == at[:, EDGE].sum()
    # the cuts come from the images: without the truth the fit and its cuts are the same
    blind, _ = _fit(scene.inputs(), "detect")
    np.testing.assert_array_equal(blind.depth, cut.depth)
    np.testing.assert_array_equal(blind.discontinuities, cut.discontinuities)
    assert not (write_outputs(plain, scene, cfg, tmp_path / "plain") / "discontinuities.png").exists()


def test_detection_needs_the_full_resolution_start():
    cfg = config_from_dict(
        {"data": {"size": SIZE}, "model": {"discontinuities": "detect"}, "fit": {"coarse_to_fine": 1}}
    )
    with pytest.raises(InputError, match="fit.coarse_to_fine: 0"):
        fit_scene(step_scene(), cfg, log=None)


def test_the_mesh_has_no_wall_across_a_cut():
    cam = default_camera(4)
    depth, mask = np.full((4, 4), 5.0), np.ones((4, 4), bool)
    whole = mesh_from_depth(cam, depth, mask)[1]
    cuts = np.zeros((2, 4, 4), bool)
    cuts[0, :, 1] = True  # between columns 1 and 2, every row
    split = mesh_from_depth(cam, depth, mask, cuts)[1]
    assert len(whole) == 2 * 9 and len(split) == 2 * 6  # the three blocks across the cut are gone
    cols = np.argwhere(mask)[:, 1]
    assert not any({1, 2} <= set(cols[f]) for f in split)
