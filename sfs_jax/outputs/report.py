"""``report.json``: metrics, timing, solver steps and termination of every stage, model, machine."""

from __future__ import annotations

import dataclasses
import os
import platform

import jax
import numpy as np

from ..fitting.stages import termination
from .serialize import to_jsonable

try:
    import resource  # peak memory in the report; Unix only
except ImportError:  # pragma: no cover - Windows
    resource = None

__all__ = ["machine", "fit_termination", "build_report"]


def machine() -> dict:
    """Where the outputs were computed: platform, Python, CPUs, JAX backend and devices, package
    versions and the peak resident memory so far (MiB, Unix)."""
    versions = {}
    for name in ("jax", "jaxlib", "optimistix", "equinox", "lineax", "numpy"):
        try:
            versions[name] = __import__(name).__version__
        except (ImportError, AttributeError):
            versions[name] = None
    out = {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "jax_backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "versions": versions,
    }
    if resource is not None:
        kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
        out["peak_rss_mib"] = kib / 1024.0
    return out


def fit_termination(stages) -> dict:
    """The fit's termination (:func:`sfs_jax.fitting.stages.termination`: ``converged``, and
    ``result`` the worst stage's, so a first stage that hit max steps is not hidden by a last
    that converged) with ``per_stage``, every stage's ``{"name", "result"}`` in order."""
    return {**termination(stages), "per_stage": [{"name": s.name, "result": s.result} for s in stages]}


def build_report(result, scene, extra_report: dict | None = None) -> dict:
    """The content of ``report.json`` (see :func:`sfs_jax.outputs.write_outputs`); JSON-ready."""
    extra = dict(extra_report or {})
    timing = dict(result.timing)
    extra_timing = extra.pop("timing", {}) or {}
    load_s = extra.pop("load_s", extra_timing.pop("load_s", None))
    timing.update(extra_timing)
    if load_s is not None:
        timing["load_s"] = float(load_s)
        timing["fit_total_s"] = timing.get("total_s")
        timing["total_s"] = float(load_s) + float(timing.get("total_s") or 0.0)
    steps = [dataclasses.asdict(s) for s in result.stages]
    report = {
        "scene": {
            "name": scene.name,
            "height": scene.shape[0],
            "width": scene.shape[1],
            "num_images": scene.num_images,
            "mask_pixels": int(np.sum(scene.mask)),
        },
        "metrics": dict(result.metrics),
        "timing": timing,
        "steps": steps,
        "total_steps": int(sum(s["steps"] for s in steps)),
        "final_cost": steps[-1]["cost"] if steps else None,
        "termination": fit_termination(result.stages),
        "start": {
            "working_distance": result.init.get("working_distance"),
            "truth_inputs": list(result.init.get("truth_inputs", [])),
            "discontinuities": result.init.get("discontinuities"),
        },
        "model": {k: v for k, v in result.model.items() if k != "ladder"},
        "model_ladder": list(result.model.get("ladder", [])),
        "init": dict(result.init),
        "machine": machine(),
    }
    if getattr(result, "depth_prior", None) is not None:
        # the partial-depth prior: known depths used and the fit's RMSE against them
        report["depth_prior"] = dict(result.depth_prior)
    report.update(extra)
    return to_jsonable(report)
