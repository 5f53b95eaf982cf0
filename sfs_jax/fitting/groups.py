"""Fitting started captures together: every pyramid level's stages of a group of members
batched (:func:`fit_group`), in chunks that fit in memory (:func:`memory_chunks`).  Used by
:mod:`sfs_jax.fitting.batch` (captures) and :mod:`sfs_jax.fitting.tiles` (tiles of one capture)."""

from __future__ import annotations

import json
from collections.abc import Callable

from ..config import Config
from ..memory import BASE_BYTES, available_bytes
from .driver import FitResult, FitStart, finish_fit, level_tag, level_template
from .members import fit_level_batch, structure_key

__all__ = ["batch_groups", "fit_group", "fit_in_groups", "group_key", "memory_chunks"]


def memory_chunks(needs: list, available: float | None = None) -> list[list[int]]:
    """Consecutive chunks of a group whose batched fit fits in 90 % of the memory available:
    the fixed part (:data:`sfs_jax.memory.BASE_BYTES`) once, each member's working arrays
    (its estimated peak less that) summed; at least one member a chunk."""
    have = 0.9 * (available_bytes() if available is None else available)
    chunks, current, total = [], [], BASE_BYTES
    for i, need in enumerate(needs):
        extra = max(need - BASE_BYTES, 0.0)
        if current and total + extra > have:
            chunks.append(current)
            current, total = [], BASE_BYTES
        current.append(i)
        total += extra
    if current:
        chunks.append(current)
    return chunks


def fit_group(starts: list, cfg: Config, log: Callable | None) -> list[FitResult]:
    """The members of one group (their :class:`~sfs_jax.fitting.driver.FitStart`), every
    level's stages batched (:func:`fit_level_batch`); their results as each one's own fit."""
    first = starts[0]
    params = [st.template for st in starts]
    reports: list[list] = [[] for _ in starts]
    if cfg.fit.refine:
        n = len(first.levels)
        for i in range(n):
            templates = params if i == 0 else [level_template(p, st, i) for p, st in zip(params, starts)]
            params, reps = fit_level_batch(
                [st.levels[i] for st in starts], cfg, templates, first.stage_cfgs, log, level_tag(i, n)
            )
            for r, rep in zip(reports, reps):
                r += rep
    return [finish_fit(st, cfg, p, r, log) for st, p, r in zip(starts, params, reports)]


def group_key(start: FitStart, cfg: Config) -> tuple:
    """What members of one group share: the configured fit (model, fit, loss, the prior's
    weight, the saturation of generated images), each pyramid level's grid and image stack,
    and the structure of the start (lights, material, camera, known depths)."""
    fit_cfg = cfg.model_dump(include={"model", "fit", "loss"}, mode="json")
    fit_cfg["prior_weight"] = None if cfg.depth_prior is None else cfg.depth_prior.weight
    fit_cfg["saturation"] = cfg.data.saturation if cfg.data.format == "synthetic" else None
    shapes = tuple((tuple(lv.images.shape), tuple(lv.mask.shape), lv.valid is None) for lv in start.levels)
    lv0 = start.levels[0]
    structure = structure_key((start.template, lv0.camera, lv0.known_depth is None))
    return json.dumps(fit_cfg, sort_keys=True), shapes, structure


def batch_groups(starts: list, cfgs: list) -> list[list[int]]:
    """The members' indices grouped by :func:`group_key`, in order of first appearance."""
    groups: dict = {}
    for i, (st, c) in enumerate(zip(starts, cfgs)):
        groups.setdefault(group_key(st, c), []).append(i)
    return list(groups.values())


def fit_in_groups(starts: list, cfgs: list, needs: list, log: Callable | None) -> list[tuple]:
    """Every started member fitted with its group (:func:`batch_groups`), a group in chunks
    that fit in memory (:func:`memory_chunks` of the members' estimated peaks ``needs``):
    per member, in order, (its result, its group's index, the members fitted with it)."""
    out: list = [None] * len(starts)
    groups = batch_groups(starts, cfgs)
    if log and starts:
        sizes = ", ".join(f"{len(g)} x {tuple(starts[g[0]].scene.shape)}" for g in groups)
        log(f"  {len(starts)} members, {len(groups)} group(s) of one shape and schedule: {sizes}")
    for gi, group in enumerate(groups):
        for chunk in memory_chunks([needs[i] for i in group]):
            members = [group[j] for j in chunk]
            if log and len(chunk) < len(group):
                log(f"group {gi}: {len(members)} of its {len(group)} members at once (memory)")
            for i, res in zip(members, fit_group([starts[i] for i in members], cfgs[members[0]], log)):
                out[i] = (res, gi, len(members))
    return out
