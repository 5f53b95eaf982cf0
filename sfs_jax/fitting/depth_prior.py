"""The partial-depth prior: sparse known depths read from a file (or sampled from the truth,
an explicit opt-in) and attached to the scene, and the report of their use."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from ..config import Config
from ..io._common import read_npy
from ..preprocess import downsample_known_depth
from ..scene import DataError, Scene

__all__ = ["attach_depth_prior", "depth_prior_report"]


def _read_prior_map(path, key: str) -> np.ndarray:
    a = read_npy(path, f"depth_prior.{key}")
    p = Path(path)
    if a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    if a.ndim != 2 or not np.issubdtype(a.dtype, np.number):
        raise DataError(f"depth_prior.{key} {p}: expected an (H, W) array of numbers, got {a.dtype} {a.shape}")
    return np.asarray(a, np.float64)


def _prior_from_file(scene: Scene, dp) -> tuple[np.ndarray, np.ndarray | None, dict]:
    z = _read_prior_map(dp.path, "path")
    bad = np.isinf(z) | (z < 0)
    if bad.any():
        raise DataError(
            f"depth_prior.path {dp.path}: {int(bad.sum())} depths are negative or infinite; depths are "
            "camera-frame z > 0, with NaN or 0 where unknown"
        )
    z = np.where(z > 0, z, np.nan)
    w = None
    if dp.weights is not None:
        w = _read_prior_map(dp.weights, "weights")
        if w.shape != z.shape:
            raise DataError(
                f"depth_prior.weights {dp.weights}: shape {w.shape} differs from depth_prior.path's "
                f"{z.shape}; give one weight per pixel of the depth map"
            )
        known = np.isfinite(z)
        if not np.all(np.isfinite(w[known])) or np.any(w[known] < 0):
            n = int(np.sum(~np.isfinite(w[known]) | (w[known] < 0)))
            raise DataError(
                f"depth_prior.weights {dp.weights}: {n} weights at known depths are negative or not "
                "finite; give confidences >= 0"
            )
        w = np.where(known, w, 0.0)
    h, wd = scene.shape
    f = int(scene.meta.get("downsample", 1))
    if z.shape == (h, wd):
        pass
    elif f > 1 and (z.shape[0] // f, z.shape[1] // f) == (h, wd):
        z, w = downsample_known_depth(z, w, f)  # the files' resolution: as data.downsample did the images
    else:
        at = f" ({h * f}x{wd * f} before data.downsample {f}; {h}x{wd} after)" if f > 1 else f" ({h}x{wd})"
        raise DataError(
            f"depth_prior.path {dp.path}: shape {z.shape[0]}x{z.shape[1]} differs from the images'"
            f"{at}; give a depth map of the image size"
        )
    return z, w, {"source": str(dp.path)} | ({"weights": str(dp.weights)} if dp.weights else {})


def _prior_from_truth(scene: Scene, dp) -> tuple[np.ndarray, None, dict]:
    """Samples of the true depth: the explicit opt-in ``depth_prior.fraction`` (for demos and
    tests), named truth-derived in the report."""
    if scene.truth is None or scene.truth.depth is None:
        raise DataError(
            f"depth_prior.fraction samples the true depth, which {scene.name!r} has none of (loaded data "
            "without ground truth): give depth_prior.path, a .npy depth map, instead"
        )
    m = np.asarray(scene.mask, bool)
    idx = np.flatnonzero(m)
    n = max(1, int(round(dp.fraction * idx.size)))
    rng = np.random.default_rng(dp.seed)
    pick = rng.choice(idx, size=n, replace=False)
    z = np.full(m.shape, np.nan)
    z.flat[pick] = np.asarray(scene.truth.depth, np.float64).flat[pick] + dp.noise * rng.standard_normal(n)
    return (
        z,
        None,
        {
            "source": f"fraction {dp.fraction} of the true depth",
            "truth_derived": True,
            "noise": dp.noise,
            "seed": dp.seed,
        },
    )


def attach_depth_prior(scene: Scene, cfg: Config) -> Scene:
    """The scene with ``cfg.depth_prior``'s known depths as ``Scene.known_depth``/``known_weight``
    (read from ``depth_prior.path`` at the image files' resolution and block-averaged as
    ``data.downsample`` did the images, or sampled from the true depth at ``depth_prior.fraction``
    of the mask pixels).  A scene that already carries known depths, or a config without the
    section, is returned as it is.  Every scene transform (downsample, crop, pyramid) carries
    them from here on."""
    dp = cfg.depth_prior
    if dp is None or scene.known_depth is not None:
        return scene
    z, w, info = _prior_from_file(scene, dp) if dp.path is not None else _prior_from_truth(scene, dp)
    out = dataclasses.replace(
        scene, known_depth=np.asarray(z, np.float32), known_weight=None if w is None else np.asarray(w, np.float32)
    )
    kw = out.known_depth_weights()
    n = int(np.sum(kw > 0))
    if n == 0:
        why = "all NaN or 0" if not np.isfinite(z).any() else "every known depth lies outside the mask or weighs 0"
        raise DataError(
            f"depth_prior.path {dp.path}: no usable known depth inside the mask ({why}); check the file "
            "(NaN or 0 marks unknown depths) and depth_prior.weights"
        )
    return dataclasses.replace(out, meta={**scene.meta, "depth_prior": {**info, "weight": dp.weight}})


def depth_prior_report(scene: Scene, depth, start_depth=None) -> dict | None:
    """How the partial-depth prior was used: the number of known depths (inside the mask, weight
    > 0) and the RMSE of ``depth`` (and of ``start_depth``) against them, at the fit's resolution."""
    kw = scene.known_depth_weights()
    if kw is None:
        return None
    sel = kw > 0
    k = np.asarray(scene.known_depth, np.float64)[sel]
    rmse = lambda d: float(np.sqrt(np.mean((np.asarray(d, np.float64)[sel] - k) ** 2)))  # noqa: E731
    out = dict(scene.meta.get("depth_prior", {}))
    out["known_depths"] = int(sel.sum())
    out["rmse"] = rmse(depth)
    if start_depth is not None:
        out["start_rmse"] = rmse(start_depth)
    return out
