"""Strict JSON of what a fit produces: numbers, arrays, dataclasses, equinox modules, lights."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import equinox as eqx
import jax
import numpy as np

from ..model.lights import num_lights

__all__ = ["to_jsonable", "write_json", "module_to_json", "lights_to_json"]


def to_jsonable(x):
    """Plain Python for :func:`json.dump`: numpy / JAX scalars → float / int / bool, arrays →
    nested lists, dataclasses and mappings → dicts, tuples → lists, paths → strings, and
    non-finite floats → None (strict JSON has no NaN)."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type) and not isinstance(x, eqx.Module):
        return to_jsonable(dataclasses.asdict(x))
    if isinstance(x, eqx.Module):
        return module_to_json(x)
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, set)):
        return [to_jsonable(v) for v in x]
    if isinstance(x, (str, bool)) or x is None:
        return x
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        x = float(x)
        return x if math.isfinite(x) else None
    if isinstance(x, np.bool_):
        return bool(x)
    if hasattr(x, "shape") and hasattr(x, "dtype"):  # numpy or JAX array
        a = np.asarray(x)
        return to_jsonable(a.item()) if a.ndim == 0 else [to_jsonable(v) for v in a]
    return str(x)


def write_json(path: Path, obj):
    """``obj`` as strict JSON (:func:`to_jsonable`, indented) in ``path``."""
    Path(path).write_text(json.dumps(to_jsonable(obj), indent=2, allow_nan=False) + "\n")


def module_to_json(module) -> dict:
    """An equinox module as ``{"type": class name, field: value, ...}``, walking every field
    (static ones included) and nested modules such as a light's falloff; arrays become lists."""
    out = {"type": type(module).__name__}
    for f in dataclasses.fields(module):
        v = getattr(module, f.name)
        out[f.name] = module_to_json(v) if isinstance(v, eqx.Module) else to_jsonable(v)
    return out


def _unstack(lights, k: int, i: int):
    """Light ``i`` of a rig stacked along a leading axis of length ``k`` (unstacked leaves are
    shared by every light and kept whole)."""

    def pick(x):
        if eqx.is_array(x) and x.ndim >= 1 and x.shape[0] == k:
            return x[i]
        return x

    return jax.tree.map(pick, lights)


def lights_to_json(lights) -> dict:
    """``{"frame": ..., "lights": [one entry per light]}`` for a stacked light module (see
    :func:`sfs_jax.model.lights.stack`); each entry is :func:`module_to_json` of that light."""
    k = num_lights(lights)
    return {
        "frame": "opencv camera frame: x right, y down, z forward; lengths in scene units",
        "lights": [module_to_json(_unstack(lights, k, i)) for i in range(k)],
    }
