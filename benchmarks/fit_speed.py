"""Fit speed and accuracy of the structured LM against its peers, side by side in one run.

    python benchmarks/fit_speed.py --quick      # 64², 128² (a few minutes on 2 cores)
    python benchmarks/fit_speed.py              # 64² … 512², and scipy_trf at 256²
    python benchmarks/fit_speed.py --sizes 64 128 256 --tol 1e-4 1e-5   # both solvers stop at 1e-4

Scene: the synthetic sphere with a blob albedo, 8 near point lights, Lambert, noise-free; the
fit starts as a user's fit does (``fit_scene``'s start, :func:`sfs_jax.fitting.start.initial_params`):
the least-squares + integration baseline at the working distance the images give (estimated and
refined by its trials; ``--init-depth Z`` states one instead), on the mask's bounding box
(+2 pixels; the 256² sphere: 214²).  No ground truth enters the start or the fit.  Problems:
depth + albedo free, and depth only (albedo held at its least-squares start).  The tolerances are
the config's defaults unless ``--tol`` is given.  Rows (JSON, ``benchmarks/results/fit_speed.json``)
carry the machine, versions, config, the start's working distance and seed; times are after
compilation (compile time apart).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax.numpy as jnp  # noqa: E402

import sfs_jax  # noqa: E402,F401  (XLA:CPU workaround first)
from sfs_jax.config import config_from_dict  # noqa: E402
from sfs_jax.energy import to_physical  # noqa: E402
from sfs_jax.fitting.metrics import metrics  # noqa: E402
from sfs_jax.fitting.problem import build_problem, image_scale  # noqa: E402
from sfs_jax.fitting.pyramid import crop_to_mask  # noqa: E402
from sfs_jax.fitting.stages import run_stage  # noqa: E402
from sfs_jax.fitting.start import initial_params  # noqa: E402
from sfs_jax.model.geometry import normals_from_depth  # noqa: E402
from sfs_jax.synthetic import make_scene  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def machine():
    """The shared metadata of every benchmark row (benchmarks/common.py)."""
    import common

    return common.machine()


def benchmark_scene(size, seed=0):
    """The benchmark's scene, cropped to the mask's bounding box as ``fit_scene`` fits it."""
    return crop_to_mask(make_scene(scene="sphere", size=size, num_lights=8, albedo="blobs", seed=seed))[0]


def config(size, solver="lm", max_steps=40, seed=0, tol=None, init_depth=None):
    fit = {"solver": solver, "max_steps": max_steps}
    if init_depth:
        fit["init_depth"] = init_depth
    if tol:
        fit.update(rtol=tol[0], atol=tol[1])
    return config_from_dict({"data": {"size": size, "seed": seed}, "fit": fit, "loss": {"data": "l2"}})


def start(sc, size, seed=0, init_depth=None):
    """The user's start (from the capture's inputs alone): parameters and the working distance."""
    t0 = time.perf_counter()
    template, info = initial_params(sc.inputs(), config(size, seed=seed, init_depth=init_depth), sc.lights)
    wd = info["working_distance"]
    return template, {"value": wd["value"], "source": wd["source"], "start_s": time.perf_counter() - t0}


def one(sc, size, solver, problem_kind, template, wd, max_steps=40, seed=0, tol=None, repeats=1):
    cfg = config(size, solver, max_steps, seed, tol, init_depth=wd["value"])
    names = ("depth", "albedo") if problem_kind == "depth+albedo" else ("depth",)
    inputs = sc.inputs()  # what a capture has: the truth is for the metrics below
    problem = build_problem(inputs, cfg, template, names)  # depth only: albedo stays at the start's
    from sfs_jax.config import StageConfig

    st = StageConfig(name=problem_kind, free=list(names), loss="l2")
    runs, compile_s = [], None
    for _ in range(repeats):  # the first run compiles (in-process cache): later runs time the fit alone
        raw, rep = run_stage(st, dict(problem.init_raw), problem, cfg, image_scale(inputs), log=None)
        runs.append(rep.seconds)
        compile_s = rep.compile_seconds if compile_s is None else compile_s
    params = to_physical(raw, problem)
    n = np.asarray(normals_from_depth(sc.camera, params.depth, jnp.asarray(sc.mask)))
    m = metrics(sc, np.asarray(params.depth), n, np.asarray(params.material.albedo))
    return {
        "size": size,
        "solver": solver,
        "problem": problem_kind,
        "steps": rep.steps,
        "result": rep.result,
        "fit_s": float(np.median(runs)),
        "fit_runs_s": runs,
        "repeats": repeats,
        "compile_s": compile_s,
        "cost": rep.cost,
        "rtol": cfg.fit.rtol,
        "atol": cfg.fit.atol,
        "cg_steps": cfg.fit.cg_steps,
        "model_mean_angular_error_deg": m["model_mean_angular_error_deg"],
        "depth_rel_rmse": m["depth_rel_rmse"],
        "working_distance": wd["value"],
        "working_distance_source": wd["source"],
        "start_s": wd["start_s"],
        "seed": seed,
        "max_steps": max_steps,
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--sizes", type=int, nargs="*")
    ap.add_argument("--solvers", nargs="*")
    ap.add_argument(
        "--tol",
        type=float,
        nargs=2,
        metavar=("RTOL", "ATOL"),
        help="fit.rtol and fit.atol for every solver (scipy: ftol = xtol = RTOL); default the config's",
    )
    ap.add_argument(
        "--init-depth",
        type=float,
        metavar="Z",
        help="start at this stated working distance (fit.init_depth); default: estimated from the images",
    )
    ap.add_argument("--repeats", type=int, default=3, help="timed runs of each lm fit (median; scipy_trf runs once)")
    args = ap.parse_args()
    sizes = args.sizes or ([64, 128] if args.quick else [64, 128, 256, 512])
    solvers = args.solvers or ["lm", "scipy_trf"]
    rows = []
    mach = machine()
    for size in sizes:
        sc = benchmark_scene(size)
        template, wd = start(sc, size, init_depth=args.init_depth)
        print(
            f"{size:5d}² start: working distance {wd['value']:.4g} ({wd['source']}), {wd['start_s']:.1f} s", flush=True
        )
        for kind in ("depth", "depth+albedo"):
            for solver in solvers:
                if solver == "scipy_trf" and size > (128 if args.quick else 256):
                    continue
                reps = 1 if solver == "scipy_trf" else args.repeats
                row = one(sc, size, solver, kind, template, wd, tol=args.tol, repeats=reps)
                row["machine"] = mach
                rows.append(row)
                RESULTS.mkdir(parents=True, exist_ok=True)  # rows so far survive an interrupted run
                (RESULTS / "fit_speed.json").write_text(json.dumps(rows, indent=1))
                print(
                    f"{size:5d}² {kind:13s} {solver:10s} steps {row['steps']:4d}  fit {row['fit_s']:8.2f} s  "
                    f"compile {row['compile_s']:6.2f} s  error {row['model_mean_angular_error_deg']:.4f}°  "
                    f"depth rel rmse {row['depth_rel_rmse']:.2e}  ({row['result']})",
                    flush=True,
                )
    # ratios measured in this run
    for size in sizes:
        for kind in ("depth", "depth+albedo"):
            a = [r for r in rows if r["size"] == size and r["problem"] == kind and r["solver"] == "lm"]
            b = [r for r in rows if r["size"] == size and r["problem"] == kind and r["solver"] == "scipy_trf"]
            if a and b:
                print(f"{size}² {kind}: scipy_trf / lm wall-time ratio {b[0]['fit_s'] / a[0]['fit_s']:.1f}")
    lm = [r for r in rows if r["solver"] == "lm" and r["problem"] == "depth+albedo"]
    if len(lm) >= 2:
        px = np.array([r["size"] ** 2 for r in lm], float)
        t = np.array([r["fit_s"] for r in lm])
        slope = np.polyfit(np.log(px), np.log(t), 1)[0]
        print(f"lm depth+albedo time ∝ pixels^{slope:.2f} over {sizes}")
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "fit_speed.json").write_text(json.dumps(rows, indent=1))
    print(f"wrote {RESULTS / 'fit_speed.json'}")


if __name__ == "__main__":
    main()
