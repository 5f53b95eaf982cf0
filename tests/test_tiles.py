"""fit.tiles: the tiling, the offsets that reconcile tiles, the blend, the seam figures, the
tile count chosen from the memory estimate, and a tiled fit against the untiled one."""

import dataclasses

import numpy as np
import pytest

from sfs_jax.config import config_from_dict
from sfs_jax.errors import InputError
from sfs_jax.fitting import check_fit_memory, fit_scene
from sfs_jax.fitting.pyramid import bucket_shape, fit_grid_shape, mask_box
from sfs_jax.fitting.tiles import (
    blend,
    feather,
    seam_figures,
    tile_boxes,
    tile_offsets,
    tiles_per_side,
    whole_cuts,
)
from sfs_jax.memory import fit_peak_bytes
from sfs_jax.synthetic import make_scene


def test_cores_partition_the_grid_and_tiles_share_one_size():
    boxes = tile_boxes((50, 37), 3, 4)
    cover = np.zeros((50, 37), int)
    shapes = set()
    for core, tile in boxes:
        cover[core] += 1
        shapes.add((tile[0].stop - tile[0].start, tile[1].stop - tile[1].start))
        for c, t in zip(core, tile):
            assert t.start <= c.start and c.stop <= t.stop  # each tile holds its core
    assert np.all(cover == 1) and len(boxes) == 9 and len(shapes) == 1


def test_feather_is_one_on_the_core_and_falls_towards_inner_edges():
    core, tile = tile_boxes((40, 40), 2, 5)[0]  # the top-left tile: inner edges right and below
    w = feather(core, tile, (40, 40))
    assert np.all(w[: core[0].stop - 5, : core[1].stop - 5] == 1.0)  # left and top: the image border
    assert w[0, -1] < 0.1 and w[-1, 0] < 0.1 and np.all(w > 0)


def test_whole_cuts_are_the_tiles_cuts_read_on_their_cores():
    rng = np.random.default_rng(1)
    shape = (30, 41)
    cuts = rng.random((2, *shape)) < 0.1
    boxes = tile_boxes(shape, 3, 4)
    # each tile sees the whole grid's cuts inside it, and cuts of its own in its overlap, which
    # the neighbour whose core that is decides
    own = []
    for core, tile in boxes:
        c = cuts[(slice(None), *tile)].copy()
        rel = tuple(slice(k.start - t.start, k.stop - t.start) for k, t in zip(core, tile))
        outside = np.ones(c.shape[1:], bool)
        outside[rel] = False
        c[:, outside] = rng.random((2, int(outside.sum()))) < 0.5
        own.append(c)
    assert np.array_equal(whole_cuts(own, boxes, shape), cuts)
    assert whole_cuts([None] * len(boxes), boxes, shape) is None
    # a tile without cuts contributes none
    some = whole_cuts([None] + own[1:], boxes, shape)
    core0 = (slice(None), *boxes[0][0])
    assert not some[core0].any() and np.array_equal(
        some[:, boxes[-1][0][0], boxes[-1][0][1]], cuts[:, boxes[-1][0][0], boxes[-1][0][1]]
    )


def test_offsets_recover_the_shifts_between_tiles():
    rng = np.random.default_rng(0)
    shape = (40, 40)
    z = rng.normal(size=shape).cumsum(0).cumsum(1) * 0.01 + 5.0
    boxes = tile_boxes(shape, 2, 4)
    tiles = [t for _, t in boxes]
    shifts = np.array([0.3, -0.1, 0.05, -0.25])
    depths = [z[t] + s for t, s in zip(tiles, shifts)]
    masks = [np.ones((t[0].stop - t[0].start, t[1].stop - t[1].start), bool) for t in tiles]
    o = tile_offsets(depths, masks, tiles)
    np.testing.assert_allclose(shifts + o, np.mean(shifts + o), atol=1e-12)  # every tile on one level
    weights = [feather(c, t, shape) for c, t in boxes]
    joined = blend([d + oi for d, oi in zip(depths, o)], weights, tiles, shape)
    np.testing.assert_allclose(joined - joined.mean(), z - z.mean(), atol=1e-12)


def test_seam_figures_see_a_step_at_a_border_and_none_on_a_smooth_field():
    shape = (32, 32)
    v, u = np.mgrid[0:32, 0:32]
    z = 5.0 + 0.01 * u + 0.02 * v
    n = np.dstack([np.zeros(shape), np.zeros(shape), -np.ones(shape)])
    mask = np.ones(shape, bool)
    cores = [c for c, _ in tile_boxes(shape, 2, 4)]
    smooth = seam_figures(z, n, mask, cores)
    assert smooth["border_pairs"] > 0 and smooth["depth_jump_rel_max"] < 1e-12
    stepped = z + 0.05 * (v >= 16)
    got = seam_figures(stepped, n, mask, cores, ref_depth=z, ref_normals=n)
    assert got["depth_jump_rel_max"] == pytest.approx(0.05 / np.median(stepped), rel=1e-6)


def _tile_peak(scene, n, overlap):
    """The estimated peak of an untiled fit (n = 1) or of one tile's: on the grid it is fitted
    on, padded to its bucket."""
    if n == 1:
        h, w = fit_grid_shape(scene.mask)
        return fit_peak_bytes(h * w, scene.num_images)
    rows, cols = mask_box(scene.mask)
    _, (tr, tc) = tile_boxes((rows.stop - rows.start, cols.stop - cols.start), n, overlap)[0]
    h, w = bucket_shape((tr.stop - tr.start, tc.stop - tc.start))
    return fit_peak_bytes(h * w, scene.num_images)


def test_auto_tiles_only_what_does_not_fit_and_the_refusal_names_tiles():
    small = make_scene(scene="sphere", size=64, num_lights=8)
    # 4000 images (a broadcast view: no memory), so that the images, not the fixed part, set the peak
    scene = dataclasses.replace(small, images=np.broadcast_to(small.images[:1], (4000,) + small.images.shape[1:]))
    cfg = config_from_dict({"data": {"size": 64}, "fit": {"tiles": "auto", "tile_overlap": 4}})
    whole = _tile_peak(scene, 1, 4)
    assert tiles_per_side(scene, cfg, available=whole / 0.9 * 1.01) == 1
    assert _tile_peak(scene, 2, 4) < whole / 1.5
    assert tiles_per_side(scene, cfg, available=whole / 0.9 * 0.99) == 2  # the 2x2 tile fits
    have = _tile_peak(scene, 3, 4) * 1.01
    n = tiles_per_side(scene, cfg, available=have / 0.9)
    assert _tile_peak(scene, n, 4) <= have < _tile_peak(scene, n - 1, 4)  # the fewest tiles that fit
    untiled = config_from_dict({"data": {"size": 64}})
    assert tiles_per_side(scene, untiled, available=1.0) == 1  # fit.tiles: none (the default)
    with pytest.raises(InputError, match="no tiling"):
        tiles_per_side(scene, cfg, available=1.0)
    huge = dataclasses.replace(small, images=np.broadcast_to(small.images[:1], (10**6,) + small.images.shape[1:]))
    with pytest.raises(InputError, match=r"fit in tiles \(fit.tiles: auto\)"):
        check_fit_memory(huge)


@pytest.mark.slow
def test_a_tiled_fit_matches_the_untiled_one_at_its_seams():
    """48² heightfield, 8 point lights, 0.5 % noise, in 2 × 2 tiles (overlap 8) against the
    untiled fit: one working distance shared by the tiles (estimated once on the capture), the
    depth continuous across the tile borders and the normals there as good as elsewhere."""
    scene = make_scene(scene="heightfield", size=48, num_lights=8, albedo="blobs", noise=0.005)
    base = {"data": {"size": 48}, "fit": {"max_steps": 30}}
    whole = fit_scene(scene, config_from_dict(base), log=None)
    tiled = fit_scene(
        scene, config_from_dict({**base, "fit": {"max_steps": 30, "tiles": 2, "tile_overlap": 8}}), log=None
    )
    info = tiled.init["tiles"]
    assert (info["per_side"], info["tiles"]) == (2, 4)
    assert "downsampled" in tiled.init["working_distance"]["estimated_on"]
    cores = [c for c, _ in tile_boxes(scene.shape, 2, 8)]
    seams = seam_figures(tiled.depth, tiled.normals, scene.mask, cores, whole.depth, whole.normals)
    print(seams, tiled.metrics["mean_angular_error_deg"], whole.metrics["mean_angular_error_deg"])
    assert seams["border_pairs"] > 50
    assert seams["depth_jump_rel_max"] < 1e-3  # a border step against the untiled fit's step there
    assert seams["normal_error_deg_border"] < 2.0 * seams["normal_error_deg_elsewhere"] + 0.05
    assert tiled.metrics["mean_angular_error_deg"] < 1.2 * whole.metrics["mean_angular_error_deg"] + 0.05
