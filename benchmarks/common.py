"""Shared pieces of the benchmark scripts: machine and version metadata, JSON result files,
timing with compile time apart and medians over repeats, and a synthetic-fit runner on
``sfs_jax.fitting.fit_scene``.

Every result file is ``benchmarks/results/NAME.json``::

    {"benchmark": NAME, "preset": "quick"|"full"|..., "machine": {...}, "started": ISO time,
     "wall_s": seconds of the whole script, "rows": [{...}, ...]}

A row that failed (exception, NaN, divergence, error above the threshold) carries a ``failed``
string saying why; a sweep never stops on one.  Nothing here asserts anything about time.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
import traceback
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).resolve().parent / "results"
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

#: a fit whose mean angular error (degrees, against the true normals) exceeds this has failed
FAIL_DEG = 5.0
#: the synthetic scene the speed benchmarks share: a blob-albedo Lambertian sphere under a ring
#: of 8 near point lights, noise-free (each benchmark adds its size and variations)
SPHERE_BLOBS = {
    "scene": "sphere",
    "num_lights": 8,
    "albedo": "blobs",
    "light_type": "point",
    "light_distance": 5.0,
    "reflectance": "lambert",
    "noise": 0.0,
    "seed": 0,
}

#: the metrics a fit row keeps
METRIC_KEYS = (
    "mean_angular_error_deg",
    "median_angular_error_deg",
    "model_mean_angular_error_deg",
    "depth_rel_rmse",
    "depth_rmse_after_shift",
    "albedo_rel_error_after_scale",
    "image_rmse",
)


def setup_jax(cache: bool = True):
    """Import sfs_jax first (its XLA:CPU workaround), then turn on JAX's persistent compilation
    cache (``$SFS_JAX_CACHE`` or ``~/.cache/sfs_jax/jax``, as the CLI): the fits compile for
    tens of seconds per distinct program, and the scripts share programs on purpose."""
    import jax

    import sfs_jax  # noqa: F401

    if cache:
        from sfs_jax.apps.commands import setup_jax_cache

        setup_jax_cache()
    return jax


def _version(mod: str):
    try:
        from importlib.metadata import version

        return version(mod)
    except Exception:
        return None


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True, timeout=10
        )
        return out.stdout.strip() or None
    except Exception:
        return None


def git_dirty() -> list | None:
    """Tracked files of the package with uncommitted changes (the figures were measured on them)."""
    try:
        out = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no", "--", "sfs_jax"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=10,
        )
        return [ln[3:] for ln in out.stdout.splitlines() if ln.strip()]
    except Exception:
        return None


def machine() -> dict:
    """Where and with what the figures were measured (every result file carries it)."""
    info = {
        "cpu": _cpu_name(),
        "arch": platform.machine(),
        "cores": os.cpu_count(),
        "cores_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "python": platform.python_version(),
        "os": platform.system(),
        # other work on the machine when the run started (the figures' noise)
        "load_avg_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
    }
    for mod in ("jax", "jaxlib", "optimistix", "lineax", "equinox", "jaxopt", "scipy", "numpy"):
        info[mod] = _version(mod)
    try:
        import jax

        info["backend"] = jax.default_backend()
        info["device"] = getattr(jax.devices()[0], "device_kind", str(jax.devices()[0]))
    except Exception:
        pass
    info["git_commit"] = git_commit()
    info["git_dirty"] = git_dirty()
    return info


def now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


class Results:
    """A result file written after every row (an interrupted sweep keeps what it measured)."""

    def __init__(self, name: str, preset: str, path: Path | None = None, **extra):
        self.path = Path(path) if path else RESULTS / f"{name}.json"
        self.t0 = time.perf_counter()
        self.doc = {
            "benchmark": name,
            "preset": preset,
            "machine": machine(),
            "started": now(),
            "wall_s": 0.0,
            **extra,
            "rows": [],
        }

    @property
    def rows(self) -> list:
        return self.doc["rows"]

    def add(self, row: dict) -> dict:
        """Append a row (it carries the machine and the run it came from) and save the file."""
        row.setdefault("machine", self.doc["machine"])
        row.setdefault("run_started", self.doc["started"])
        self.rows.append(row)
        self.save()
        return row

    def save(self):
        self.doc["wall_s"] = time.perf_counter() - self.t0
        write_json(self.path, self.doc)


def _clean(x):
    """JSON-safe: numpy scalars and arrays to Python, NaN/inf to None."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def write_json(path: Path, doc) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(_clean(doc), indent=1) + "\n")
    tmp.replace(path)


def read_json(path: Path) -> dict:
    doc = json.loads(Path(path).read_text())
    if isinstance(doc, list):  # older scripts wrote a bare list of rows
        doc = {"benchmark": Path(path).stem, "rows": doc}
    return doc


def median(xs):
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return statistics.median(xs) if xs else None


def time_fn(fn, *args, repeats: int = 5):
    """(compile_s, median_s, runs): the first call (trace, compile, one run) apart, one warm-up
    call, then the median of ``repeats`` calls, each ended by ``block_until_ready``."""
    import jax

    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    jax.block_until_ready(fn(*args))
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        runs.append(time.perf_counter() - t0)
    return first, statistics.median(runs), runs


# --------------------------------------------------------------------------- synthetic fits


def scene_and_config(data: dict, model: dict | None = None, fit: dict | None = None, loss: dict | None = None):
    """The synthetic scene and the validated config of one benchmark fit.  ``data`` holds
    :func:`sfs_jax.synthetic.make_scene` options (the config's ``data`` keys)."""
    from sfs_jax.config import config_from_dict
    from sfs_jax.synthetic import make_scene

    raw = {
        "data": {"format": "synthetic", **data},
        "model": dict(model or {}),
        "fit": dict(fit or {}),
        "loss": dict(loss or {}),
    }
    cfg = config_from_dict(raw)
    scene = make_scene(**cfg.data.scene_options())
    return scene, cfg, raw


@contextlib.contextmanager
def init_transform(fn):
    """While active, ``fit_scene`` starts from ``fn(params, scene)`` instead of its own start
    (the driver's ``sfs_jax.fitting.start.initial_params`` wrapped; the working-distance trials inside
    :func:`sfs_jax.fitting.start.start_distance` start untransformed; nothing else of the fit changes)."""
    import sfs_jax.fitting as F

    orig = F.initial_params

    def wrapped(scene, cfg, lights, log=None):
        params, info = orig(scene, cfg, lights, log)
        return fn(params, scene), info

    F.initial_params = wrapped
    try:
        yield
    finally:
        F.initial_params = orig


def failure_reason(metrics: dict, stages: list, threshold: float = FAIL_DEG) -> str | None:
    err = metrics.get("mean_angular_error_deg")
    if (
        err is None
        or not math.isfinite(err)
        or any(v is not None and isinstance(v, float) and math.isnan(v) for v in metrics.values())
    ):
        return "nan"
    if any("diverg" in str(s) for s in stages):
        return "divergence"
    if err > threshold:
        return f"error>{threshold:g}deg"
    return None


def run_fit(scene, cfg, repeats: int = 3, transform=None, keep_result: bool = False) -> dict:
    """Fit ``scene`` ``repeats`` times with :func:`sfs_jax.fitting.fit_scene`; the row of figures.

    Optimistix solvers compile apart from the run inside ``fit_scene`` (its ``compile_s``), and
    later calls reuse the compiled program, so every call's ``fit_s`` is a post-compile time.
    ``jaxopt_lm`` and ``scipy_trf`` trace and compile inside their run: for those one more call
    goes first as the warm-up, and ``compile_s`` is that call's time minus the median.
    Never raises: an exception becomes ``failed``.  ``keep_result``: the last run's
    :class:`~sfs_jax.fitting.driver.FitResult` under ``_result`` (not written to JSON: pop it)."""
    from sfs_jax.fitting import fit_scene

    warm = cfg.fit.refine and cfg.fit.solver in ("jaxopt_lm", "scipy_trf")
    runs, first = [], None
    try:
        with init_transform(transform) if transform else contextlib.nullcontext():
            for i in range(repeats + (1 if warm else 0)):
                t0 = time.perf_counter()
                res = fit_scene(scene, cfg, log=None)
                wall = time.perf_counter() - t0
                rec = {
                    "wall_s": wall,
                    **res.timing,
                    "stages": [f"{s.name}:{s.solver}:{s.steps}:{s.result}" for s in res.stages],
                    "steps": sum(s.steps for s in res.stages),
                }
                if first is None:
                    first = rec
                    if warm:
                        continue
                runs.append(rec)
    except Exception as e:  # noqa: BLE001 - a sweep records failures as rows
        return {
            "failed": f"exception: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"[:300],
            "traceback": traceback.format_exc(limit=3)[-1500:],
        }
    fit_s = median([r["fit_s"] for r in runs])
    init_s = median([r["init_s"] for r in runs])
    compile_s = first["compile_s"]
    if warm:
        compile_s = max(first["fit_s"] - fit_s, 0.0)
    m = {k: res.metrics.get(k) for k in METRIC_KEYS}
    row = {
        "fit_s": fit_s,
        "init_s": init_s,
        "solve_s": (fit_s or 0.0) + (init_s or 0.0),
        "compile_s": compile_s,
        "first_wall_s": first["wall_s"],
        "fit_runs_s": [r["fit_s"] for r in runs],
        "repeats": len(runs),
        "steps": runs[-1]["steps"],
        "stages": runs[-1]["stages"],
        "model": res.model,
        **m,
    }
    row["failed"] = failure_reason(m, row["stages"])
    if keep_result:
        row["_result"] = res
    return row


def synthetic_fit(
    data: dict,
    model: dict | None = None,
    fit: dict | None = None,
    loss: dict | None = None,
    repeats: int = 3,
    transform=None,
    scene_hook=None,
    keep_result: bool = False,
    **tags,
) -> dict:
    """Make the scene, fit it ``repeats`` times, return the row: ``tags``, the config as given,
    the seed, the figures (:func:`run_fit`).  ``scene_hook(scene) -> scene`` edits the data
    (e.g. perturbs the lights the fit is told about) before the fit."""
    t0 = time.perf_counter()
    try:
        scene, cfg, raw = scene_and_config(data, model, fit, loss)
        if scene_hook is not None:
            scene = scene_hook(scene)
    except Exception as e:  # noqa: BLE001
        return {
            **tags,
            "config": {"data": data, "model": model, "fit": fit, "loss": loss},
            "failed": f"exception: {type(e).__name__}: {e}"[:300],
        }
    row = {
        **tags,
        "size": cfg.data.size,
        "num_lights": cfg.data.num_lights,
        "seed": cfg.data.seed,
        "method": "lm" if cfg.fit.refine else "baseline",
        "solver": cfg.fit.solver if cfg.fit.refine else None,
        "mask_pixels": int(np.asarray(scene.mask).sum()),
        "config": raw,
    }
    row.update(run_fit(scene, cfg, repeats=repeats, transform=transform, keep_result=keep_result))
    row["row_wall_s"] = time.perf_counter() - t0
    return row


def fmt(x, spec=".3g", none="–"):
    if x is None:
        return none
    if isinstance(x, float) and not math.isfinite(x):
        return none
    return format(x, spec)


def print_row(row: dict, keys=("label", "size")):
    head = " ".join(f"{row.get(k)}" for k in keys)
    print(
        f"{head}: fit {fmt(row.get('fit_s'))} s  compile {fmt(row.get('compile_s'))} s  "
        f"err {fmt(row.get('mean_angular_error_deg'), '.3f')}°  depth rel {fmt(row.get('depth_rel_rmse'), '.2e')}  "
        f"steps {row.get('steps')}  {row.get('failed') or 'ok'}",
        flush=True,
    )
