"""Real-data benchmark: every config for the shared data sets (DiLiGenT ball, UW gray / cat /
owl, the Mitsuba renders), each fitted as its config says and as plain least squares
(``fit.refine: false``), with the mean and median angular error against the ground-truth
normals, the fit and compile times and the LM steps.

    python benchmarks/real_data.py [NAME ...] [--out runs/real_data] [--no-outputs]

NAME picks runs by name (default: all; ``NAME@2`` is NAME at ``data.downsample: 2``, ``@4`` at 4;
``_linear``: without the config's ``data.gamma``; ``_gamma``: with a calibrated one it does not use).
Prints a table and writes ``benchmarks/results/real_data.json``; each fit's output folder
(PNGs, mesh, report.json) goes to ``--out``/NAME.  Needs ``../shared/data`` beside the clone.
A benchmark prints and saves; it asserts nothing.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402

CONFIGS = ROOT / "configs" / "fit"
RESULTS = Path(__file__).parent / "results" / "real_data.json"

#: (name, config, overrides): cheapest first, the full-resolution ball last
RUNS = [
    ("mitsuba_sphere_point", "mitsuba_sphere_point.yaml", []),
    ("mitsuba_heightfield_point", "mitsuba_heightfield_point.yaml", []),
    ("mitsuba_heightfield_spot", "mitsuba_heightfield_spot.yaml", []),
    ("mitsuba_sphere_area_sphere", "mitsuba_sphere_area_sphere.yaml", []),
    ("mitsuba_sphere_area_point", "mitsuba_sphere_area_point.yaml", []),
    ("mitsuba_sphere_spot", "mitsuba_sphere_spot.yaml", []),
    ("mitsuba_torus_point", "mitsuba_torus_point.yaml", []),
    # the same torus with the detected depth steps cut
    ("mitsuba_torus_point_cut", "mitsuba_torus_point.yaml", ["model.discontinuities=detect"]),
    ("mitsuba_heightfield_interreflection", "mitsuba_heightfield_interreflection.yaml", []),
    # direct light only, and the term over the whole image with three bounces
    (
        "mitsuba_heightfield_interreflection_direct",
        "mitsuba_heightfield_interreflection.yaml",
        ["model.interreflection=none"],
    ),
    (
        "mitsuba_heightfield_interreflection_r127b3",
        "mitsuba_heightfield_interreflection.yaml",
        ["model.interreflection_radius=127", "model.interreflection_bounces=3"],
    ),
    ("uw_gray@2", "uw_gray.yaml", ["data.downsample=2"]),
    # with the grey sphere's own calibrated exponent, which the config does not use (unstable)
    ("uw_gray@2_gamma", "uw_gray.yaml", ["data.downsample=2", "data.gamma=1.112"]),
    ("uw_cat@2", "uw_cat.yaml", ["data.downsample=2"]),
    ("uw_owl@2", "uw_owl.yaml", ["data.downsample=2"]),
    ("uw_gray", "uw_gray.yaml", []),
    ("uw_cat", "uw_cat.yaml", []),
    ("uw_owl", "uw_owl.yaml", []),
    ("diligent_ball_baseline", "diligent_ball_baseline.yaml", []),
    ("diligent_ball@4", "diligent_ball.yaml", ["data.downsample=4"]),
    # the files as stored (no response), the same fit otherwise
    ("diligent_ball@4_linear", "diligent_ball.yaml", ["data.downsample=4", "data.gamma=null"]),
    ("diligent_ball@2", "diligent_ball.yaml", ["data.downsample=2"]),
    ("diligent_ball", "diligent_ball.yaml", []),
]


def _errors(metrics: dict) -> tuple:
    return metrics.get("mean_angular_error_deg"), metrics.get("median_angular_error_deg")


def _masked_max(a, mask):
    import numpy as np

    v = np.asarray(a)[np.asarray(mask, bool)]
    return float(np.nanmax(v)) if v.size else None


def run_one(name: str, config: str, overrides: list, out_root: Path | None) -> dict:
    """Load, fit as configured and as least squares; the row of the table."""
    from sfs_jax.config import load_config
    from sfs_jax.fitting import fit_scene
    from sfs_jax.io.load import load_scene
    from sfs_jax.outputs import write_outputs

    cfg = load_config(CONFIGS / config, overrides)
    t0 = time.perf_counter()
    scene = load_scene(cfg)
    load_s = time.perf_counter() - t0
    base_cfg = load_config(CONFIGS / config, overrides + ["fit.refine=false"])
    base = fit_scene(scene, base_cfg, log=None)
    res = base if not cfg.fit.refine else fit_scene(scene, cfg, log=lambda s: print(f"  {name}: {s.strip()}"))
    if out_root is not None:
        write_outputs(
            res, scene, cfg, out_root / name.replace("@", "_ds"), overwrite=True, extra_report={"load_s": load_s}
        )
    bm, bmed = _errors(base.metrics)
    fm, fmed = _errors(res.metrics)
    return {
        "name": name,
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        # rows of earlier runs are kept beside new ones: each says what code measured it
        "commit": common.git_commit(),
        "uncommitted": common.git_dirty(),
        "config": f"configs/fit/{config}",
        "overrides": overrides,
        "images": scene.num_images,
        "height": scene.shape[0],
        "width": scene.shape[1],
        "mask_pixels": int(scene.mask.sum()),
        "light": res.model["light"],
        "reflectance": res.model["reflectance"],
        "method": "lm" if cfg.fit.refine else "baseline",
        "gamma": cfg.data.gamma,
        "response": cfg.data.response,
        "baseline_mean_deg": bm,
        "baseline_median_deg": bmed,
        "mean_deg": fm,
        "median_deg": fmed,
        "model_mean_deg": res.metrics.get("model_mean_angular_error_deg"),
        "depth_rmse_after_shift": res.metrics.get("depth_rmse_after_shift"),
        # sanity where there is no ground truth: a runaway albedo shows here (and makes image_rmse inf)
        "image_rmse": res.metrics.get("image_rmse"),
        "albedo_max": _masked_max(res.albedo, scene.mask),
        "load_s": load_s,
        "fit_s": res.timing["fit_s"],
        "compile_s": res.timing["compile_s"],
        "total_s": res.timing["total_s"],
        "steps": sum(s.steps for s in res.stages),
        "stages": [f"{s.name}:{s.steps}:{s.result}" for s in res.stages],
        # the start's working distance (its value and source) against the truth's median depth
        "working_distance": res.init.get("working_distance"),
        "true_median_depth": _true_median_depth(scene),
    }


def _true_median_depth(scene):
    """The median true depth inside the mask, for comparison only (None without a depth map)."""
    import numpy as np

    truth = getattr(scene, "truth", None)
    depth = getattr(truth, "depth", None)
    if depth is None:
        return None
    return float(np.median(np.asarray(depth)[np.asarray(scene.mask, bool)]))


def _fmt(x, spec=".3f"):
    return "-" if x is None else format(x, spec)


def print_table(rows):
    head = f"{'run':<28} {'K':>3} {'size':>9} {'LS mean':>8} {'LS med':>7} {'mean':>7} {'median':>7} {'fit s':>7} {'compile s':>9} {'steps':>5}"
    print(head)
    print("-" * len(head))
    for r in rows:
        print(
            f"{r['name']:<28} {r['images']:>3} {r['width']:>4}x{r['height']:<4} {_fmt(r['baseline_mean_deg']):>8} "
            f"{_fmt(r['baseline_median_deg']):>7} {_fmt(r['mean_deg']):>7} {_fmt(r['median_deg']):>7} "
            f"{r['fit_s']:>7.1f} {r['compile_s']:>9.1f} {r['steps']:>5}"
        )


def save(rows):
    """Merge ``rows`` into benchmarks/results/real_data.json (rows of other runs are kept; rows
    of runs no longer in :data:`RUNS` are dropped)."""
    import jax

    old = {}
    if RESULTS.is_file():
        try:
            old = {r["name"]: r for r in json.loads(RESULTS.read_text()).get("rows", [])}
        except (json.JSONDecodeError, AttributeError):
            old = {}
    names = {r["name"] for r in rows}
    known = {run[0] for run in RUNS}
    old = {n: r for n, r in old.items() if n in known}
    record = {
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "machine": platform.machine(),
        "processor": platform.processor(),
        "cpus": os.cpu_count(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "rows": [*(r for n, r in old.items() if n not in names), *rows],
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    tmp = RESULTS.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(record, indent=1))
    tmp.replace(RESULTS)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*", help="runs to do (default: all)")
    ap.add_argument("--out", default=str(ROOT / "runs" / "real_data"), help="folder for each fit's outputs")
    ap.add_argument("--no-outputs", action="store_true", help="write no output folders")
    args = ap.parse_args(argv)
    if not (ROOT.parent / "shared" / "data").is_dir():
        print("../shared/data not found beside the clone: nothing to benchmark", file=sys.stderr)
        return 2
    known = {r[0] for r in RUNS}
    bad = [n for n in args.names if n not in known]
    if bad:
        print(f"unknown run(s) {bad}; choose from {sorted(known)}", file=sys.stderr)
        return 2
    from sfs_jax.apps.commands import setup_jax_cache

    setup_jax_cache()  # reruns reuse the compiled fits
    runs = [r for r in RUNS if not args.names or r[0] in args.names]
    out_root = None if args.no_outputs else Path(args.out)
    rows = []
    for name, config, overrides in runs:
        print(f"{name}: {config} {' '.join(overrides)}", flush=True)
        rows.append(run_one(name, config, overrides, out_root))
        print(
            f"  {name}: LS {_fmt(rows[-1]['baseline_mean_deg'])} deg, fit {_fmt(rows[-1]['mean_deg'])} deg "
            f"(median {_fmt(rows[-1]['median_deg'])}), fit {rows[-1]['fit_s']:.1f} s",
            flush=True,
        )
        save(rows)  # after every run: a long benchmark stopped part-way keeps what it measured
    print()
    print_table(rows)
    print(f"\nwrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
