"""Fit speed and accuracy of the structured LM against its peers, side by side in one run.

    python benchmarks/fit_speed.py --quick      # 64², 128² (a few minutes on 2 cores)
    python benchmarks/fit_speed.py              # 64² … 512², and scipy_trf at 256²
    python benchmarks/fit_speed.py --sizes 64 128 256 --tol 1e-4 1e-5   # both solvers stop at 1e-4

Scene: the synthetic sphere with a blob albedo, 8 near point lights, Lambert, noise-free; the
fit starts from the least-squares + integration baseline, on the mask's bounding box (+2 pixels)
as ``fit_scene`` fits it (the 256² sphere: 214²).  Problems: depth + albedo free, and
depth only (albedo held at the truth).  Rows (JSON, ``benchmarks/results/fit_speed.json``) carry
the machine, versions, config and seed; times are after compilation (compile time apart).
"""

from __future__ import annotations

import argparse
import json
import sys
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
from sfs_jax.synthetic import OBJECT_DEPTH, make_scene  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def machine():
    """The shared metadata of every benchmark row (benchmarks/common.py)."""
    import common

    return common.machine()


def one(size, solver, problem_kind, max_steps=40, seed=0, tol=None, repeats=1):
    sc = make_scene(scene="sphere", size=size, num_lights=8, albedo="blobs", seed=seed)
    sc, _ = crop_to_mask(sc)  # the mask's bounding box, as fit_scene fits it
    # the start at a stated working distance (the generator's object distance), never the truth's
    fit = {"solver": solver, "max_steps": max_steps, "init_depth": OBJECT_DEPTH}
    if tol:
        fit.update(rtol=tol[0], atol=tol[1])
    cfg = config_from_dict({"data": {"size": size, "seed": seed}, "fit": fit, "loss": {"data": "l2"}})
    lights = sc.lights
    template, _ = initial_params(sc.inputs(), cfg, lights)
    names = ("depth", "albedo") if problem_kind == "depth+albedo" else ("depth",)
    if problem_kind == "depth":
        import equinox as eqx

        template = eqx.tree_at(lambda p: p.material.albedo, template, jnp.asarray(sc.truth.albedo))
    problem = build_problem(sc, cfg, template, names)
    from sfs_jax.config import StageConfig

    st = StageConfig(name=problem_kind, free=list(names), loss="l2")
    runs, compile_s = [], None
    for _ in range(repeats):  # the first run compiles (in-process cache): later runs time the fit alone
        raw, rep = run_stage(st, dict(problem.init_raw), problem, cfg, image_scale(sc), log=None)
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
    ap.add_argument("--repeats", type=int, default=3, help="timed runs of each lm fit (median; scipy_trf runs once)")
    args = ap.parse_args()
    sizes = args.sizes or ([64, 128] if args.quick else [64, 128, 256, 512])
    solvers = args.solvers or ["lm", "scipy_trf"]
    rows = []
    mach = machine()
    for size in sizes:
        for kind in ("depth", "depth+albedo"):
            for solver in solvers:
                if solver == "scipy_trf" and size > (128 if args.quick else 256):
                    continue
                row = one(size, solver, kind, tol=args.tol, repeats=1 if solver == "scipy_trf" else args.repeats)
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
