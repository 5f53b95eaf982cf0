"""A capture beyond one device's memory in overlapping tiles (``fit.tiles``), as NASA Ames'
``parallel_sfs`` does: the image cut into n × n tiles of one size, each reaching
``fit.tile_overlap`` pixels into its neighbours; the tiles fitted as a batch
(:func:`sfs_jax.fitting.groups.fit_group`, in chunks that fit in memory); one depth offset per
tile by least squares over the overlaps (:func:`tile_offsets`), which makes the depth map
continuous; then the tiles blended with weights that ramp across each overlap
(:func:`feather`).  :func:`seam_figures` measures what is left at the tile borders.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..config import Config
from ..errors import InputError
from ..memory import available_bytes, fit_peak_bytes
from ..preprocess import downsample
from ..scene import Scene
from .discontinuities import cuts_report
from .driver import FitResult, start_fit
from .groups import fit_in_groups
from .metrics import metrics
from .pyramid import bucket_shape, cut_to_box, fit_grid_shape

__all__ = [
    "blend",
    "cut_scene",
    "feather",
    "fit_tiled",
    "seam_figures",
    "shared_working_distance",
    "tile_boxes",
    "tile_offsets",
    "tiles_per_side",
    "whole_cuts",
]

#: the most tiles per side ``fit.tiles: auto`` tries
MAX_TILES_PER_SIDE = 64
#: the longest side of the downsampled copy of the capture on which the tiles' one working
#: distance is estimated
SHARED_DISTANCE_SIDE = 256


def _tile_pixels(shape: tuple, n: int, overlap: int) -> int:
    """Pixels of the grid one tile of an n × n tiling of ``shape`` is fitted on: the tile padded
    to its bucket, as its fit pads it (:func:`~sfs_jax.fitting.pyramid.bucket_shape`)."""
    h, w = shape
    th, tw = bucket_shape((min(h, math.ceil(h / n) + 2 * overlap), min(w, math.ceil(w / n) + 2 * overlap)))
    return th * tw


def tiles_per_side(scene: Scene, cfg: Config, available: float | None = None) -> int:
    """The tiles per side ``fit.tiles`` asks for (1: untiled).  ``auto``: 1 where the whole
    fit's estimated peak (:func:`sfs_jax.memory.fit_peak_bytes`) fits in 90 % of the memory
    available, else the fewest per side whose tile fits."""
    t = cfg.fit.tiles
    if t == "none":
        return 1
    if t != "auto":
        return int(t)
    shape = fit_grid_shape(scene.mask, bucket=False)  # the box the tiles partition
    whole = fit_grid_shape(scene.mask)  # the grid an untiled fit runs on
    k, c = scene.num_images, (int(scene.images.shape[3]) if scene.images.ndim == 4 else 1)
    have = 0.9 * (available_bytes() if available is None else available)
    if fit_peak_bytes(whole[0] * whole[1], k, c) <= have:
        return 1
    for n in range(2, MAX_TILES_PER_SIDE + 1):
        if fit_peak_bytes(_tile_pixels(shape, n, cfg.fit.tile_overlap), k, c) <= have:
            return n
    raise InputError(
        f"no tiling up to {MAX_TILES_PER_SIDE} per side fits {k} images of {shape[0]}x{shape[1]} in memory: "
        "fit fewer images or downsample (data.downsample)"
    )


def tile_boxes(shape: tuple, n: int, overlap: int) -> list[tuple[tuple[slice, slice], tuple[slice, slice]]]:
    """(core, tile) boxes of an n × n tiling of ``shape``: the cores partition the grid; each
    tile is its core grown by ``overlap`` on every side, all tiles one size (clipped tiles are
    moved inwards, so they reach further into their neighbour)."""

    def spans(size):
        edges = np.linspace(0, size, n + 1).round().astype(int)
        length = min(size, int(np.max(np.diff(edges))) + 2 * overlap)
        out = []
        for a, b in zip(edges[:-1], edges[1:]):
            start = min(max(int(a) - overlap, 0), size - length)
            out.append((slice(int(a), int(b)), slice(start, start + length)))
        return out

    return [((rc, cc), (rt, ct)) for rc, rt in spans(shape[0]) for cc, ct in spans(shape[1])]


def cut_scene(scene: Scene, box: tuple[slice, slice], name: str) -> Scene:
    """The inputs of ``scene`` inside ``box`` (no truth), named ``name``."""
    return dataclasses.replace(cut_to_box(scene.inputs(), box), name=name)


def feather(core: tuple[slice, slice], tile: tuple[slice, slice], shape: tuple) -> np.ndarray:
    """A tile's blending weight (its own shape): 1 on its core, ramping down to ~0 at each edge
    of the tile that lies inside the image (none at the image's own border)."""

    def ramp(c: slice, t: slice, size: int) -> np.ndarray:
        x = np.arange(t.start, t.stop) + 0.5
        w = np.ones(len(x))
        if t.start > 0:
            w = np.minimum(w, np.clip((x - t.start) / max(c.start - t.start, 1), 0.0, 1.0))
        if t.stop < size:
            w = np.minimum(w, np.clip((t.stop - x) / max(t.stop - c.stop, 1), 0.0, 1.0))
        return np.maximum(w, 1e-6)

    return np.outer(ramp(core[0], tile[0], shape[0]), ramp(core[1], tile[1], shape[1]))


def tile_offsets(depths: list, masks: list, tiles: list) -> np.ndarray:
    """One additive depth offset per tile: least squares of (z_a + o_a) − (z_b + o_b) over every
    overlap of two tiles' masks (each pixel one residual), their mean fixed at 0."""
    rows, rhs = [], []
    for a in range(len(tiles)):
        for b in range(a + 1, len(tiles)):
            (ra, ca), (rb, cb) = tiles[a], tiles[b]
            r0, r1 = max(ra.start, rb.start), min(ra.stop, rb.stop)
            c0, c1 = max(ca.start, cb.start), min(ca.stop, cb.stop)
            if r0 >= r1 or c0 >= c1:
                continue
            sa = (slice(r0 - ra.start, r1 - ra.start), slice(c0 - ca.start, c1 - ca.start))
            sb = (slice(r0 - rb.start, r1 - rb.start), slice(c0 - cb.start, c1 - cb.start))
            both = masks[a][sa] & masks[b][sb]
            if not both.any():
                continue
            d = depths[a][sa][both] - depths[b][sb][both]
            row = np.zeros(len(tiles))
            row[a], row[b] = 1.0, -1.0
            w = math.sqrt(both.sum())
            rows.append(w * row)
            rhs.append(-w * float(np.mean(d)))
    rows.append(np.ones(len(tiles)))
    rhs.append(0.0)
    return np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)[0]


def blend(fields: list, weights: list, tiles: list, shape: tuple) -> np.ndarray:
    """The weighted mean of the tiles' ``fields`` (each (h, w, ...) on its tile) on the whole
    grid; ``weights`` (h, w) per tile, 0 where the tile has no value."""
    extra = np.shape(fields[0])[2:]
    num = np.zeros(tuple(shape) + extra, np.float64)
    den = np.zeros(tuple(shape), np.float64)
    for f, w, t in zip(fields, weights, tiles):
        f = np.asarray(f, np.float64)
        num[t] += f * w.reshape(w.shape + (1,) * len(extra))
        den[t] += w
    return num / np.where(den > 0, den, 1.0).reshape(den.shape + (1,) * len(extra))


def whole_cuts(cuts: list, boxes: list, shape: tuple) -> np.ndarray | None:
    """The whole grid's cut neighbour pairs, (2, H, W) bool, from each tile's own (2, h, w)
    (:attr:`sfs_jax.scene.Scene.cuts`), each read on its tile's core (the cores partition the
    grid, so every pair is taken from the one tile whose core holds its first pixel); ``boxes``
    are :func:`tile_boxes`' (core, tile) pairs.  None where no tile has cuts."""
    if all(c is None for c in cuts):
        return None
    out = np.zeros((2, *shape), bool)
    for c, (core, tile) in zip(cuts, boxes):
        if c is None:
            continue
        rel = tuple(slice(k.start - t.start, k.stop - t.start) for k, t in zip(core, tile))
        out[(slice(None), *core)] = np.asarray(c, bool)[(slice(None), *rel)]
    return out


def _whole_params(params, depth, albedo, specular, tile_shape):
    """A tile's fitted parameters with the blended whole-grid depth and per-pixel maps."""
    mat = params.material
    for name, full in (("albedo", albedo), ("specular", specular)):
        a = getattr(mat, name)
        if full is not None and jnp.ndim(a) >= 2 and tuple(jnp.shape(a)[:2]) == tuple(tile_shape):
            mat = eqx.tree_at(lambda m: getattr(m, name), mat, jnp.asarray(full, jnp.asarray(a).dtype))
    return eqx.tree_at(lambda p: (p.depth, p.material), params, (jnp.asarray(depth, params.depth.dtype), mat))


def shared_working_distance(scene: Scene, cfg: Config, log: Callable | None = print) -> tuple[Config, dict | None]:
    """One working distance for every tile: where the config gives none (``fit.init_depth``,
    ``data.working_distance``), the start's estimate (least squares, refined by trials) on the
    capture block-averaged to at most :data:`SHARED_DISTANCE_SIDE` pixels a side, given to the
    tiles as ``fit.init_depth``.  Each tile estimating its own repeated the search on a
    megapixel grid per tile, and gave each tile its own depth scale.  Returns the tiles'
    config and the estimate (None: the config's distance)."""
    if cfg.fit.init_depth or cfg.data.working_distance:
        return cfg, None
    factor = max(1, math.ceil(max(scene.shape) / SHARED_DISTANCE_SIDE))
    small = downsample(scene.inputs(), factor)
    wd = dict(start_fit(small, cfg, None).init["working_distance"])
    wd["estimated_on"] = f"the capture downsampled x{factor} ({small.shape[0]}x{small.shape[1]})"
    if log:
        log(
            f"fit.tiles: working distance {wd['value']:.4g} ({wd['source']} on {wd['estimated_on']}), shared by every tile"
        )
    return cfg.model_copy(update={"fit": cfg.fit.model_copy(update={"init_depth": wd["value"]})}), wd


def fit_tiled(scene: Scene, cfg: Config, n: int, log: Callable | None = print) -> FitResult:
    """Fit a truth-free ``scene`` in n × n overlapping tiles fitted as a batch, their depth
    offsets reconciled (:func:`tile_offsets`) and their maps blended (:func:`feather`).  The
    result's ``init['tiles']`` holds the tiling, the offsets and :func:`seam_figures`."""
    t0 = time.perf_counter()
    shape, ov = scene.shape, cfg.fit.tile_overlap
    boxes = [(c, t) for c, t in tile_boxes(shape, n, ov) if np.asarray(scene.mask)[t].sum() >= 16]
    if not boxes:
        raise InputError(f"fit.tiles: {n} per side leaves no tile with 16 mask pixels: use fewer tiles")
    tiles = [t for _, t in boxes]
    th, tw = tiles[0][0].stop - tiles[0][0].start, tiles[0][1].stop - tiles[0][1].start
    k, c = scene.num_images, (int(scene.images.shape[3]) if scene.images.ndim == 4 else 1)
    if log:
        log(f"fit.tiles: {len(tiles)} tiles of {th}x{tw} ({n} per side, overlap {ov}) fitted as a batch")
    cfg, shared = shared_working_distance(scene, cfg, log)
    starts = [start_fit(cut_scene(scene, t, f"{scene.name} tile {i}"), cfg, None) for i, t in enumerate(tiles)]
    needs = [fit_peak_bytes(int(np.prod(st.scene.shape)), k, c) for st in starts]
    results = [r for r, _, _ in fit_in_groups(starts, [cfg] * len(starts), needs, log)]
    masks = [np.asarray(scene.mask)[t] for t in tiles]
    offsets = tile_offsets([r.depth for r in results], masks, tiles)
    weights = [feather(core, t, shape) * m for (core, t), m in zip(boxes, masks)]
    depth = blend([r.depth + o for r, o in zip(results, offsets)], weights, tiles, shape)
    covered = blend([np.ones((th, tw))] * len(tiles), weights, tiles, shape) > 0
    mask = np.asarray(scene.mask, bool)
    depth = np.where(covered & mask, depth, float(np.median(depth[covered & mask]))).astype(np.float32)
    normals = blend([r.normals for r in results], weights, tiles, shape)
    normals = (normals / np.maximum(np.linalg.norm(normals, axis=-1, keepdims=True), 1e-12)).astype(np.float32)
    albedo = blend([r.albedo for r in results], weights, tiles, shape).astype(np.float32)
    spec = None
    if results[0].specular is not None:
        spec = blend([r.specular for r in results], weights, tiles, shape).astype(np.float32)
    pred = np.stack([blend([r.images[j] for r in results], weights, tiles, shape).astype(np.float32) for j in range(k)])
    params = _whole_params(results[0].params, depth, albedo, spec, (th, tw))
    stages = [dataclasses.replace(s, name=f"tile{i}:{s.name}") for i, r in enumerate(results) for s in r.stages]
    info = {
        "per_side": n,
        "tiles": len(tiles),
        "tile_shape": [th, tw],
        "overlap": ov,
        "offsets": [float(o) for o in offsets],
        "seams": seam_figures(depth, normals, mask, [b for b, _ in boxes]),
    }
    timing = {
        "init_s": sum(r.timing["init_s"] for r in results),
        "fit_s": sum(r.timing["fit_s"] for r in results) / max(len(results), 1),
        "compile_s": max(r.timing["compile_s"] for r in results),
        "total_s": time.perf_counter() - t0,
    }
    init = {**results[0].init, "tiles": info}
    if shared is not None:
        init["working_distance"] = shared
    cuts = whole_cuts([r.cuts for r in results], boxes, shape)
    if cuts is not None:  # the whole grid's, not the first tile's
        init["discontinuities"] = cuts_report(cuts, mask)
    scores = metrics(scene, depth, normals, albedo, pred)
    return FitResult(
        params, depth, normals, albedo, spec, pred, stages, timing, results[0].model, scores, init, cuts=cuts
    )


def _border_pairs(cores: list, shape: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Pixel index pairs (first, second) adjacent across an inner core border, rows then cols."""
    h, w = shape
    rows = sorted({c[0].start for c in cores if 0 < c[0].start < h})
    cols = sorted({c[1].start for c in cores if 0 < c[1].start < w})
    a, b = [], []
    for r in rows:
        a += [np.ravel_multi_index((np.full(w, r - 1), np.arange(w)), shape)]
        b += [np.ravel_multi_index((np.full(w, r), np.arange(w)), shape)]
    for c in cols:
        a += [np.ravel_multi_index((np.arange(h), np.full(h, c - 1)), shape)]
        b += [np.ravel_multi_index((np.arange(h), np.full(h, c)), shape)]
    if not a:
        return np.zeros(0, int), np.zeros(0, int)
    return np.concatenate(a), np.concatenate(b)


def _angle_deg(n1, n2):
    return np.degrees(np.arccos(np.clip(np.sum(n1 * n2, -1), -1.0, 1.0)))


def seam_figures(depth, normals, mask, cores: list, ref_depth=None, ref_normals=None) -> dict:
    """What the tiling leaves at the inner core borders.  Without a reference: the depth step
    across a border against the steps beside it (|Δz_border − (Δz_before + Δz_after)/2|, relative
    to the median depth) and the normal turn across a border against the median turn between
    neighbours elsewhere.  With ``ref_depth`` / ``ref_normals`` (the untiled fit): the step
    differences against the reference's steps, and the normal error at the borders and away."""
    shape = np.shape(depth)
    z, n, m = np.asarray(depth, np.float64).ravel(), np.asarray(normals, np.float64).reshape(-1, 3), np.ravel(mask)
    a, b = _border_pairs(cores, shape)
    if a.size == 0:
        return {"border_pairs": 0}
    step = b - a  # +w across a row border, +1 across a column border
    a0, b1 = a - step, b + step
    inside = (a0 >= 0) & (b1 < z.size)
    sel = inside & m[a] & m[b] & m[np.clip(a0, 0, z.size - 1)] & m[np.clip(b1, 0, z.size - 1)]
    a, b, a0, b1 = a[sel], b[sel], a0[sel], b1[sel]
    scale = float(np.median(np.abs(z[m])))
    out = {"border_pairs": int(a.size)}
    if a.size == 0:
        return out
    if ref_depth is None:
        jump = np.abs((z[b] - z[a]) - 0.5 * ((z[a] - z[a0]) + (z[b1] - z[b]))) / scale
        turn = _angle_deg(n[a], n[b])
        ref_turn = _angle_deg(n[:-1][m[:-1] & m[1:]], n[1:][m[:-1] & m[1:]])
        out.update(
            depth_jump_rel_mean=float(np.mean(jump)),
            depth_jump_rel_max=float(np.max(jump)),
            normal_turn_deg_mean=float(np.mean(turn)),
            neighbour_turn_deg_median=float(np.median(ref_turn)),
        )
        return out
    zr, nr = np.asarray(ref_depth, np.float64).ravel(), np.asarray(ref_normals, np.float64).reshape(-1, 3)
    jump = np.abs((z[b] - z[a]) - (zr[b] - zr[a])) / scale
    border = np.zeros(z.size, bool)
    border[a], border[b] = True, True
    err = _angle_deg(n, nr)
    out.update(
        depth_jump_rel_mean=float(np.mean(jump)),
        depth_jump_rel_max=float(np.max(jump)),
        depth_rel_diff_max=float(np.max(np.abs(z - zr)[m]) / scale),
        normal_error_deg_border=float(np.mean(err[border & m])),
        normal_error_deg_elsewhere=float(np.mean(err[~border & m])),
    )
    return out
