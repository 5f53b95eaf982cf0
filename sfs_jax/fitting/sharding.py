"""One fit over several devices (``fit.devices``): a 1-D mesh of image rows, and the row
sharding of every array of a problem that lies on the image grid (depth, albedo, images,
weights, mask), for GSPMD to run the stencils, the multigrid and the CG reductions sharded.

The arrays stay where they are; the compiled solve constrains them
(:func:`jax.lax.with_sharding_constraint`), which also takes a row count the devices do not
divide (GSPMD pads the last shard).  See docs/scale.md for a GPU and for several hosts.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ..config import Config
from ..errors import InputError

__all__ = ["ROWS", "constrain_rows", "device_count", "row_axis", "row_mesh"]

#: the mesh axis the image rows are laid out over
ROWS = "rows"


def device_count(cfg: Config) -> int:
    """The number of devices ``fit.devices`` asks for (``auto``: every local device); more
    than there are is refused with one line."""
    have = jax.local_device_count()
    want = cfg.fit.devices
    if want == "auto":
        return have
    if want > have:
        raise InputError(
            f"fit.devices: {want} but JAX sees {have} local device(s); use fit.devices: auto or at most {have} "
            f"(on CPU, XLA_FLAGS=--xla_force_host_platform_device_count={want} makes {want} devices)"
        )
    return int(want)


def row_mesh(n: int) -> Mesh | None:
    """A 1-D mesh of the first ``n`` local devices along :data:`ROWS`; None for one device."""
    if n <= 1:
        return None
    return Mesh(np.array(jax.local_devices()[:n]), (ROWS,))


def row_axis(shape: tuple, grid: tuple) -> int | None:
    """The axis of ``shape`` that holds the image rows of a ``grid`` (H, W) field: the first i
    with shape[i:i+2] == grid; None for an array not on the grid (lights, scalars)."""
    h, w = grid
    for i in range(len(shape) - 1):
        if shape[i] == h and shape[i + 1] == w:
            return i
    return None


def _constrain(x, mesh: Mesh, grid: tuple):
    if not isinstance(x, jax.Array) or x.ndim < 2:
        return x
    axis = row_axis(tuple(x.shape), grid)
    if axis is None:
        return x
    spec = PartitionSpec(*([None] * axis + [ROWS]))
    return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, spec))


def constrain_rows(tree, mesh: Mesh, grid: tuple):
    """``tree`` (inside a traced function) with each array on the ``grid`` laid out by image
    rows over ``mesh``; the other leaves as they are (replicated, where GSPMD puts them)."""
    return jax.tree.map(lambda x: _constrain(x, mesh, grid), tree)
