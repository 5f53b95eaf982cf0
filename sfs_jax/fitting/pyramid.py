"""The fit's grids: the crop to the mask's bounding box (padded to a bucket size, so captures
of nearby sizes share one compiled program) and back, and the coarse-to-fine pyramid with the
prolongation of a coarse level's parameters to the next finer one."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from scipy import ndimage

from ..model.render import SceneParams
from ..preprocess import downsample
from ..scene import DataError, Scene

__all__ = [
    "bucket_shape",
    "bucket_size",
    "mask_box",
    "crop_params",
    "crop_to_mask",
    "cut_to_box",
    "fit_grid_shape",
    "map_pixel_maps",
    "pad_params",
    "prolong_params",
    "pyramid",
    "uncrop",
    "uncrop_params",
    "upsample_field",
]


def mask_box(mask, margin: int = 2) -> tuple[slice, slice]:
    """Rows and columns of the mask's bounding box grown by ``margin`` pixels (clipped)."""
    v, u = np.nonzero(mask)
    h, w = mask.shape
    return (
        slice(max(int(v.min()) - margin, 0), min(int(v.max()) + margin + 1, h)),
        slice(max(int(u.min()) - margin, 0), min(int(u.max()) + margin + 1, w)),
    )


#: the bucket sides of one octave, in eighths of its power of two: steps of 1.25, 1.3 and
#: 1.23 (…, 64, 80, 104, 128, 160, 208, 256, …), so no crop is padded by more than 30 % per
#: side, and the boundaries miss the crops of the commonest sizes (a 112² and a 120² synthetic
#: scene crop to 94 and 102 pixels: one bucket, 104)
BUCKET_EIGHTHS = (8, 10, 13)


def bucket_size(n: int) -> int:
    """The bucket a grid side of ``n`` pixels is padded to: the smallest 2^k·e/8 ≥ n, e in
    :data:`BUCKET_EIGHTHS` (16 at least)."""
    k = 4
    while True:
        for e in BUCKET_EIGHTHS:
            b = (2**k * e) // 8
            if b >= n:
                return b
        k += 1


def bucket_shape(shape) -> tuple[int, int]:
    """(bucket_size(h), bucket_size(w))."""
    return bucket_size(shape[0]), bucket_size(shape[1])


def _pad_grid(a, shape, lead: int = 0, fill=0):
    """``a`` (lead axes, h, w, ...) padded with ``fill`` at the bottom and right to ``shape``
    (the origin stays: pixel coordinates, the camera and the multigrid's coarse nodes with it)."""
    if a is None:
        return None
    a = np.asarray(a)
    h, w = a.shape[lead : lead + 2]
    pad = [(0, 0)] * lead + [(0, shape[0] - h), (0, shape[1] - w)] + [(0, 0)] * (a.ndim - lead - 2)
    return np.pad(a, pad, constant_values=fill)


def fit_grid_shape(mask, margin: int = 2, bucket: bool = True) -> tuple[int, int]:
    """(h, w) of the grid a fit of ``mask`` runs on: the mask's box (:func:`mask_box`), padded to
    its :func:`bucket_shape` as :func:`crop_to_mask` pads it for the fit."""
    rows, cols = mask_box(mask, margin)
    shape = (rows.stop - rows.start, cols.stop - cols.start)
    return bucket_shape(shape) if bucket else shape


def crop_to_mask(scene: Scene, margin: int = 2, bucket: bool = False) -> tuple[Scene, tuple[slice, slice]]:
    """The scene cut to the mask's bounding box (+ ``margin``), the principal point moved by the
    cut so every pixel keeps its ray: X(u', v') of the cut is X(u' + u0, v' + v0) of the whole.
    The fit's arrays span the whole grid, so background around a small object costs time only
    (DiLiGenT's ball fills 5% of its images).  ``bucket``: the cut padded at the bottom and right
    to :func:`bucket_shape` (no mask, no valid pixel, zero images there), so captures of nearby
    sizes share one compiled program; ``box`` is the cut itself either way (:func:`uncrop` takes
    the padded arrays)."""
    rows, cols = mask_box(scene.mask, margin)
    shape = (rows.stop - rows.start, cols.stop - cols.start)
    return cut_to_box(scene, (rows, cols), bucket_shape(shape) if bucket else shape), (rows, cols)


def cut_to_box(scene: Scene, box: tuple[slice, slice], shape: tuple | None = None) -> Scene:
    """``scene`` inside ``box``, its truth too, padded at the bottom and right to ``shape``
    (default: the box's own), the principal point moved by the cut so every pixel keeps its ray."""
    rows, cols = box
    shape = (rows.stop - rows.start, cols.stop - cols.start) if shape is None else shape

    def cut(a, lead=0):
        return _pad_grid(None if a is None else np.asarray(a)[(slice(None),) * lead + (rows, cols)], shape, lead)

    cam = scene.camera
    cam = eqx.tree_at(lambda c: (c.cx, c.cy), cam, (cam.cx - cols.start, cam.cy - rows.start))
    truth = None if scene.truth is None else scene.truth.map(cut, lambda a: cut(a, 1))
    return dataclasses.replace(
        scene,
        images=cut(scene.images, 1),
        mask=cut(scene.mask),
        camera=cam,
        valid=cut(scene.valid, 1),
        truth=truth,
        known_depth=cut(scene.known_depth),
        known_weight=cut(scene.known_weight),
        cuts=cut(scene.cuts, 1),
    )


def _trim(a, box, lead: int = 0):
    """A cut array (lead axes, h, w, ...) without the bucket padding past ``box``."""
    h, w = box[0].stop - box[0].start, box[1].stop - box[1].start
    return a[(slice(None),) * lead + (slice(0, h), slice(0, w))]


def uncrop(a, box, shape, lead: int = 0, fill=0.0):
    """A cut array (lead axes, h, w, ...; padded past ``box`` or not) pasted into a
    ``fill``-valued one of the whole ``shape``."""
    if a is None:
        return None
    a = _trim(np.asarray(a), box, lead)
    out = np.full(a.shape[:lead] + tuple(shape) + a.shape[lead + 2 :], fill, a.dtype)
    out[(slice(None),) * lead + box] = a
    return out


def map_pixel_maps(params: SceneParams, grid: tuple, fn) -> SceneParams:
    """``params`` with ``fn`` applied to each per-pixel material map (albedo, specular) that
    lies on the ``grid`` (H, W); a uniform albedo or a global specular strength is kept."""
    mat = params.material
    for name in ("albedo", "specular"):
        a = getattr(mat, name)
        if jnp.ndim(a) >= 2 and tuple(jnp.shape(a)[:2]) == tuple(grid):
            mat = eqx.tree_at(lambda m: getattr(m, name), mat, fn(a))
    return eqx.tree_at(lambda p: p.material, params, mat)


def uncrop_params(params: SceneParams, box, shape) -> SceneParams:
    """Fitted parameters on the whole grid: depth (the median outside the box), per-pixel
    albedo and specular maps (0 outside)."""
    cut_shape = tuple(np.shape(params.depth))
    z = _trim(np.asarray(params.depth), box)
    depth = jnp.asarray(uncrop(z, box, shape, fill=float(np.median(z))))
    params = map_pixel_maps(params, cut_shape, lambda a: jnp.asarray(uncrop(a, box, shape)))
    return eqx.tree_at(lambda p: p.depth, params, depth)


def crop_params(params: SceneParams, box, shape=None) -> SceneParams:
    """Whole-grid parameters cut to ``box`` (the inverse of :func:`uncrop_params`), padded to
    ``shape`` (a bucket, :func:`pad_params`) when given."""
    z = params.depth
    cut = map_pixel_maps(params, jnp.shape(z), lambda a: jnp.asarray(a)[box])
    cut = eqx.tree_at(lambda p: p.depth, cut, jnp.asarray(z)[box])
    return cut if shape is None else pad_params(cut, shape)


def pad_params(params: SceneParams, shape) -> SceneParams:
    """Parameters of a cut padded at the bottom and right to ``shape``: depth with its edge
    values, per-pixel material maps with 0 (outside the mask, no residual reads them)."""
    z = np.asarray(params.depth)
    cut_shape = z.shape
    if cut_shape == tuple(shape):
        return params
    pad = [(0, shape[0] - cut_shape[0]), (0, shape[1] - cut_shape[1])]
    depth = jnp.asarray(np.pad(z, pad, mode="edge"), params.depth.dtype)
    params = map_pixel_maps(params, cut_shape, lambda a: jnp.asarray(_pad_grid(a, shape), jnp.asarray(a).dtype))
    return eqx.tree_at(lambda p: p.depth, params, depth)


def _fill_outside(a, mask):
    """``a`` (H, W[, C]) with every pixel outside ``mask`` set to its nearest inside pixel's
    value, so interpolation near the silhouette reads object values only."""
    a = np.asarray(a)
    idx = ndimage.distance_transform_edt(~np.asarray(mask, bool), return_distances=False, return_indices=True)
    return a[idx[0], idx[1]]


def _extrapolate_ring(a, mask):
    """``a`` (H, W) with each pixel just outside ``mask`` set to the linear extrapolation
    2·a(p+d) − a(p+2d) from its inside 4-neighbours p+d (averaged over the directions that have
    two inside pixels; the neighbour's value where only one is inside), and the mask grown by
    that ring.  Keeps a field's slope across the silhouette instead of flattening it there."""
    a = np.asarray(a, np.float64)
    mask = np.asarray(mask, bool)
    h, w = mask.shape
    pad = lambda x, fill: np.pad(x, 2, constant_values=fill)  # noqa: E731
    ap, mp = pad(a, 0.0), pad(mask, False)
    num, lin, one, near = (np.zeros((h, w)) for _ in range(4))
    for dv, du in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        n1 = (slice(2 + dv, 2 + dv + h), slice(2 + du, 2 + du + w))
        n2 = (slice(2 + 2 * dv, 2 + 2 * dv + h), slice(2 + 2 * du, 2 + 2 * du + w))
        in1, in2 = mp[n1], mp[n1] & mp[n2]
        lin += np.where(in2, 2.0 * ap[n1] - ap[n2], 0.0)
        num += in2
        near += np.where(in1, ap[n1], 0.0)
        one += in1
    ring = ~mask & (one > 0)
    val = np.where(num > 0, lin / np.maximum(num, 1), near / np.maximum(one, 1))
    return np.where(ring, val, a), mask | ring


def upsample_field(a, coarse_mask, fine_shape, factor: int = 2, extrapolate: bool = False):
    """A coarse pixel field (h, w[, C]) bilinearly interpolated onto the fine grid of
    ``fine_shape``: fine pixel u sits at coarse coordinate (u − (f − 1)/2)/f, the inverse of
    :func:`sfs_jax.preprocess.downsample`'s block averaging; values outside the coarse mask are
    replaced by the nearest inside ones first.  ``extrapolate`` (a 2-D field): the ring just
    outside the mask is extrapolated linearly first (:func:`_extrapolate_ring`), so fine pixels
    beyond the coarse silhouette keep its slope — depth, whose nearest-value fill made the fine
    border flat (normals off by tens of degrees there; a Blinn–Phong fit then ran its border
    albedos away)."""
    a = np.asarray(a, np.float64)
    if extrapolate:
        a, coarse_mask = _extrapolate_ring(a, coarse_mask)
    a = _fill_outside(a, coarse_mask)
    v = (np.arange(fine_shape[0]) - (factor - 1) / 2.0) / factor
    u = (np.arange(fine_shape[1]) - (factor - 1) / 2.0) / factor
    vv, uu = np.meshgrid(v, u, indexing="ij")
    one = lambda x: ndimage.map_coordinates(x, [vv, uu], order=1, mode="nearest")
    if a.ndim == 2:
        return one(a)
    return np.stack([one(a[..., c]) for c in range(a.shape[-1])], -1)


def pyramid(scene: Scene, levels: int) -> list[Scene]:
    """The scene at 1/2^levels, …, 1/2, 1 resolution (coarsest first); a level whose mask would
    vanish or fall under 16 pixels is left out."""
    out = [scene]
    for lvl in range(1, levels + 1):
        f = 2**lvl
        if min(scene.shape) // f < 4:
            break
        try:
            s = downsample(scene, f)
        except DataError:
            break
        if s.mask.sum() < 16:
            break
        out.insert(0, s)
    return out


def prolong_params(params: SceneParams, coarse: Scene, fine: Scene) -> SceneParams:
    """A coarse level's fitted parameters as the start of the next finer level: depth and
    per-pixel material maps upsampled, lights, gains and global material kept."""
    depth = upsample_field(params.depth, coarse.mask, fine.shape, extrapolate=True)
    depth = np.where(fine.mask, depth, float(np.median(depth[fine.mask])))
    params = map_pixel_maps(
        params,
        coarse.shape,
        lambda a: jnp.asarray(upsample_field(a, coarse.mask, fine.shape).astype(np.asarray(a).dtype)),
    )
    return eqx.tree_at(lambda p: p.depth, params, jnp.asarray(depth, params.depth.dtype))
