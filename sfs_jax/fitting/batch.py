"""Many captures in one go: :func:`fit_batch`, each capture's fit as :func:`~sfs_jax.fitting.fit_scene`
gives it, with the captures of one shape and schedule solved together.

Each member is started alone (crop, light model, least-squares start: :func:`start_fit`); the
members whose cropped grids, image counts, models and configs agree form a group
(:func:`sfs_jax.fitting.groups.batch_groups`), and each group runs every stage as one vmapped solve
(:func:`sfs_jax.fitting.members.fit_level_batch`): one compile per stage for the group, and
per-member stopping.  A group larger than the memory available is fitted in chunks
(:func:`sfs_jax.fitting.groups.memory_chunks`).  ``model: auto`` members climb the model ladder alone.
"""

from __future__ import annotations

from collections.abc import Callable

from ..config import Config
from ..errors import InputError
from ..scene import Scene
from . import check_fit_memory, fit_scene, selects_model, truth_opt_ins, with_truth_metrics
from .driver import FitResult, start_fit
from .groups import fit_in_groups
from .sharding import device_count
from .stages import termination
from .tiles import tiles_per_side

__all__ = ["batch_summary", "fit_batch"]


def fit_batch(scenes: list[Scene], cfg: Config | list[Config], log: Callable | None = print) -> list[FitResult]:
    """Fit each of ``scenes`` (with ``cfg``, or one config per scene) as
    :func:`~sfs_jax.fitting.fit_scene` fits it alone, the members of one group (:func:`sfs_jax.fitting.groups.batch_groups`)
    solved together: one vmapped, compiled solve per stage.  Returns the results in order;
    each's ``init['batch']`` names its group and the group's size."""
    cfgs = list(cfg) if isinstance(cfg, (list, tuple)) else [cfg] * len(scenes)
    if not scenes:
        raise InputError("fit_batch needs at least one scene")
    if len(cfgs) != len(scenes):
        raise InputError(
            f"fit_batch got {len(scenes)} scenes and {len(cfgs)} configs: give one config, or one per scene"
        )
    if log and any(device_count(c) > 1 for c in cfgs):
        log("fit.devices lays one fit over devices; a batch's groups run on one device")
    results: list = [None] * len(scenes)
    alone = [fitted_alone(s, c) for s, c in zip(scenes, cfgs)]
    batched = [i for i, why in enumerate(alone) if why is None]
    needs = [check_fit_memory(scenes[i], None) for i in batched]  # refused before any work
    truths, starts = {}, []
    for i, (scene, c, why) in enumerate(zip(scenes, cfgs, alone)):
        if why is not None:
            if log:
                log(f"member {i} ({scene.name}): {why}: fitted alone")
            results[i] = fit_scene(scene, c, log=log)
            continue
        scene, inputs, init_params, truth_inputs = truth_opt_ins(scene, c)
        truths[i] = (scene, truth_inputs)
        starts.append(start_fit(inputs, c, log, init_params))
    if log:
        log(f"fit_batch: {len(scenes)} captures, {len(batched)} of them batched")
    fitted = fit_in_groups(starts, [cfgs[i] for i in batched], needs, log)
    for i, (res, gi, n) in zip(batched, fitted):
        scene, truth_inputs = truths[i]
        res = with_truth_metrics(res, scene, cfgs[i], truth_inputs)
        res.init["batch"] = {"group": gi, "members": n}
        results[i] = res
    return results


def fitted_alone(scene: Scene, cfg: Config) -> str | None:
    """Why a member is fitted by :func:`~sfs_jax.fitting.fit_scene` alone rather than with its
    group (None: it is batched): the model ladder, the interreflection rounds and tiles each
    run their own fits."""
    if selects_model(cfg):
        return "model auto: the model ladder runs for it"
    if cfg.model.interreflection != "none":
        return f"model.interreflection: {cfg.model.interreflection} refits it in rounds"
    if tiles_per_side(scene, cfg) > 1:
        return "fit.tiles: its tiles are a batch of their own"
    return None


def batch_summary(names: list[str], results: list[FitResult]) -> list[dict]:
    """One row per member: its name, grid, group, steps, times, termination and the metrics
    every fit has (and the truth's where it had them)."""
    rows = []
    for name, r in zip(names, results):
        m, b = r.metrics, r.init.get("batch", {})
        row = {
            "name": name,
            "shape": "x".join(str(s) for s in r.depth.shape),
            "group": b.get("group", ""),
            "group_size": b.get("members", 1),
            "steps": sum(s.steps for s in r.stages),
            "converged": termination(r.stages)["converged"],
            "fit_s": round(r.timing["fit_s"], 3),
            "total_s": round(r.timing["total_s"], 3),
            "image_rmse": m.get("image_rmse"),
        }
        for k in ("mean_angular_error_deg", "depth_rel_rmse"):
            if k in m:
                row[k] = m[k]
        rows.append(row)
    return rows
