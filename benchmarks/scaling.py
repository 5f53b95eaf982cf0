"""Cost growth: wall time and peak memory of the sfs_jax LM fit against the pixel count and
against the number of images, each point in a fresh process (peak RSS is then that fit's own).

    python benchmarks/scaling.py --quick     # 32², 64², 128² at 8 lights; 4, 8, 16 lights at 64²
    python benchmarks/scaling.py --sizes 64 128 256 --lights 4 8 16   # what results/scaling_64-256 ran
    python benchmarks/scaling.py             # 64² … 1024² at 8 lights; 4 … 64 lights at 128²

Scene and fit as ``speed_accuracy`` (synthetic sphere, blob albedo, noise-free, L2, point lights,
Lambert, solver ``lm``, LS + integration start).  Each point runs in a subprocess: one fit that
compiles (compile time apart), then ``--repeats`` fits whose median is the time; the peak
resident memory (``ru_maxrss``) covers compile and fits, and the RSS after importing JAX and
making the scene is recorded beside it.  Writes ``benchmarks/results/scaling.json`` and
``scaling.png`` (log–log, with the fitted exponent of time ∝ pixels^p).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402

BASE = dict(common.SPHERE_BLOBS)


def _rss_mb() -> float | None:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def child(spec: dict) -> dict:
    common.setup_jax()
    scene, cfg, _ = common.scene_and_config(spec["data"], {}, spec["fit"], {"data": "l2"})
    rss0 = _rss_mb()
    peak0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    row = common.run_fit(scene, cfg, repeats=spec["repeats"])
    row["rss_before_fit_mb"] = rss0
    row["peak_rss_before_fit_mb"] = peak0
    row["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux
    row["mask_pixels"] = int(np.asarray(scene.mask).sum())
    return row


def run_point(axis: str, size: int, k: int, repeats: int, timeout: float) -> dict:
    spec = {"data": {**BASE, "size": size, "num_lights": k}, "fit": {"solver": "lm"}, "repeats": repeats}
    tags = {
        "axis": axis,
        "size": size,
        "pixels": size * size,
        "num_lights": k,
        "seed": BASE["seed"],
        "solver": "lm",
        "config": {"data": spec["data"], "fit": spec["fit"], "loss": {"data": "l2"}},
    }
    t0 = time.perf_counter()
    try:
        out = subprocess.run(
            [sys.executable, __file__, "--child", json.dumps(spec)], capture_output=True, text=True, timeout=timeout
        )
    except subprocess.TimeoutExpired:
        return {**tags, "failed": f"timeout after {timeout:.0f} s", "process_wall_s": time.perf_counter() - t0}
    wall = time.perf_counter() - t0
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("ROW ")]
    if out.returncode != 0 or not lines:
        return {
            **tags,
            "failed": f"exit {out.returncode}: {out.stderr.strip().splitlines()[-1:] or ''}"[:300],
            "process_wall_s": wall,
        }
    return {**tags, **json.loads(lines[-1][4:]), "process_wall_s": wall}


def fit_exponent(xs, ys):
    xs, ys = np.asarray(xs, float), np.asarray(ys, float)
    ok = np.isfinite(xs) & np.isfinite(ys) & (xs > 0) & (ys > 0)
    if ok.sum() < 2:
        return None
    return float(np.polyfit(np.log(xs[ok]), np.log(ys[ok]), 1)[0])


def plot(rows, path: Path, expo: dict):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    for ax, axis, xkey, xlab in (
        (axes[0], "pixels", "pixels", "pixels (image size²)"),
        (axes[1], "images", "num_lights", "number of images (lights)"),
    ):
        pr = sorted((r for r in rows if r["axis"] == axis and not r.get("failed")), key=lambda r: r[xkey])
        if not pr:
            ax.set_title(f"{axis}: no successful point")
            continue
        x = np.array([r[xkey] for r in pr], float)
        t = np.array([r["fit_s"] for r in pr])
        ax.loglog(x, t, "o-", label=f"fit time (median), ∝ x^{expo.get(axis + '_time', float('nan')):.2f}")
        ax.loglog(
            x,
            [r["fit_s"] / max(r.get("steps") or 1, 1) for r in pr],
            "o:",
            color="tab:blue",
            alpha=0.6,
            label=f"fit time per LM step, ∝ x^{expo.get(axis + '_time_per_step', float('nan')):.2f}",
        )
        ax.loglog(x, [r["compile_s"] for r in pr], "s--", alpha=0.7, label="compile time (first fit)")
        ax.set_xlabel(xlab)
        ax.set_ylabel("seconds")
        ax.grid(True, which="both", alpha=0.3)
        ax2 = ax.twinx()
        ax2.loglog(
            x,
            [r["peak_rss_mb"] for r in pr],
            "^:",
            color="tab:red",
            label=f"peak RSS (its growth above the pre-fit RSS ∝ x^{expo.get(axis + '_memory', float('nan')):.2f})",
        )
        ax2.set_ylabel("peak resident memory (MiB)", color="tab:red")
        h1, l1 = ax.get_legend_handles_labels()
        h2, l2 = ax2.get_legend_handles_labels()
        ax.legend(h1 + h2, l1 + l2, fontsize=8, loc="upper left")
        for r in (r for r in rows if r["axis"] == axis and r.get("failed")):
            ax.axvline(r[xkey], color="k", ls=":", alpha=0.5)
            ax.text(r[xkey], ax.get_ylim()[0], f" failed: {r['failed'][:20]}", rotation=90, fontsize=7, va="bottom")
        fixed = "8 lights" if axis == "pixels" else f"{pr[0]['size']}²"
        ax.set_title(f"lm fit cost against {axis} ({fixed}, sphere, Lambert)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--timeout", type=float, default=7200.0, help="seconds per point")
    ap.add_argument("--out", type=Path, default=common.RESULTS / "scaling.json")
    ap.add_argument("--sizes", type=int, nargs="*", help="image sizes at 8 lights (default: the preset's)")
    ap.add_argument("--lights", type=int, nargs="*", help="numbers of images at 64² (quick) or 128² (full)")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--plot-only", action="store_true", help="redraw the chart from the JSON")
    args = ap.parse_args(argv)
    if args.plot_only:
        return plot(
            common.read_json(args.out)["rows"],
            args.out.with_suffix(".png"),
            {k: v for k, v in common.read_json(args.out).get("exponents", {}).items() if v is not None},
        )
    if args.child:
        print("ROW " + json.dumps(common._clean(child(json.loads(args.child)))), flush=True)
        return
    if args.repeats < 3:
        ap.error("--repeats must be at least 3 (the figures are medians)")
    sizes = args.sizes or ([32, 64, 128] if args.quick else [64, 128, 256, 512, 1024])
    ks, k_size = ([4, 8, 16], 64) if args.quick else ([4, 8, 16, 32, 64], 128)
    ks = args.lights or ks
    preset = ("quick" if args.quick else "full") + (" (custom sizes/lights)" if args.sizes or args.lights else "")
    res = common.Results("scaling", preset, args.out, base_data=BASE)
    for s in sizes:
        row = res.add(run_point("pixels", s, 8, args.repeats, args.timeout))
        common.print_row(row, keys=("axis", "size", "num_lights"))
    for k in ks:
        row = res.add(run_point("images", k_size, k, args.repeats, args.timeout))
        common.print_row(row, keys=("axis", "size", "num_lights"))
    expo = {}
    for axis, xkey in (("pixels", "pixels"), ("images", "num_lights")):
        pr = [r for r in res.rows if r["axis"] == axis and not r.get("failed")]
        expo[axis + "_time"] = fit_exponent([r[xkey] for r in pr], [r["fit_s"] for r in pr])
        expo[axis + "_time_per_step"] = fit_exponent(
            [r[xkey] for r in pr], [r["fit_s"] / max(r.get("steps") or 1, 1) for r in pr]
        )
        expo[axis + "_memory"] = fit_exponent(
            [r[xkey] for r in pr], [r["peak_rss_mb"] - r["rss_before_fit_mb"] for r in pr]
        )
    res.doc["exponents"] = expo
    res.save()
    print("fitted exponents (log–log slope):", {k: None if v is None else round(v, 2) for k, v in expo.items()})
    plot(res.rows, args.out.with_suffix(".png"), {k: v for k, v in expo.items() if v is not None})
    print(f"wrote {args.out} and {args.out.with_suffix('.png')} in {res.doc['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
