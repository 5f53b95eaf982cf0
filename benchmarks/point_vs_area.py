"""How far do point ("pinhole") lights deviate from area lights, and what does the point
approximation cost a fit?  (issue 5, the research notes' open question; the analysis is
``sfs_jax.apps.rig``, the same as ``sfs-jax rig``.)

    python benchmarks/point_vs_area.py --quick    # 6 R/d values, 32² (~3 min on 2 cores)
    python benchmarks/point_vs_area.py            # 12 R/d values, 48²

1. Irradiance deviation maps: one light (sphere, or disc facing the point) and a surface point
   on its axis at distance d; δ = (E_area - E_point)/E_point over the normal's angle ω from the
   light and R/d (beyond ω = 90°, where the point light gives 0: (E_area - E_point)/E_facing).
   Chart ``results/point_vs_area_deviation.png``.
2. Fit cost: a sphere of radius 1 at distance 5 lit by a ring of 8 area lights 5 from its centre,
   40° off the axis (rendered from the depth map, Lambert, uniform albedo 0.7, noise-free),
   fitted with the naive point lights (model.light point: depth and albedo free, L2, the default
   structured LM, 30 steps) — and with the true area model, the fit's own floor.  Error: mean
   angle against the true depth map's discretised normals.  The R/d below which the point
   model stays within 0.5° is interpolated (log–log) between the measured points.
   Chart ``results/point_vs_area.png`` (deviation summary and fit error against R/d).

The full preset writes ``point_vs_area_full.json`` / ``point_vs_area_full.png`` (the quick
preset's files are the ones the README shows).
Rows (``results/point_vs_area.json``, the format of ``benchmarks/common.py``) carry the machine,
versions, config and seed; fit times are medians over repeats after compilation (compile apart).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402  (puts the repository on sys.path)

jax = common.setup_jax()  # sfs_jax first (XLA workaround), persistent compile cache

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from sfs_jax import lights as L  # noqa: E402
from sfs_jax.apps import rig as R  # noqa: E402

TOL_DEG = 0.5
SEED = 0  # the scenes are noise-free and deterministic; recorded for the standard


def on_axis_light(kind: str, r_over_d: float):
    """A light of radius R/d at the origin facing +z, and the point (0, 0, 1) on its axis."""
    if kind == "sphere":
        light = L.SphereLight(jnp.zeros(3), r_over_d, 1.0)
    else:
        light = L.DiscLight(jnp.zeros(3), jnp.array([0.0, 0.0, 1.0]), r_over_d, 1.0, rings=12, segments=24)
    return light, R.naive_point_light(light), jnp.array([[0.0, 0.0, 1.0]])


def deviation_map(kind: str, r_over_d: np.ndarray, omegas: np.ndarray):
    """δ (len(R/d), len(ω)) on the axis (the disc is symmetric there: no azimuth)."""
    out = np.zeros((len(r_over_d), len(omegas)))
    summary = []
    for i, q in enumerate(r_over_d):
        light, point, X = on_axis_light(kind, float(q))
        e_a, e_p, e_f = R.deviation_samples(light, point, X, jnp.asarray(omegas), jnp.zeros(1))
        e_a, e_p, e_f = np.asarray(e_a, np.float64)[0, 0], np.asarray(e_p, np.float64)[0, 0], float(e_f[0])
        dev = np.asarray(R.relative_deviation(e_a, e_p, e_f))
        out[i] = dev
        summary.append(
            {
                "kind": "deviation",
                "light": kind,
                "r_over_d": float(q),
                "worst_of_facing": float(np.abs(e_a - e_p).max() / e_f),
                "axis_relative": float(dev[0]),
                "worst_relative_60deg": float(np.abs(dev[omegas <= np.radians(60) + 1e-9]).max()),
                "horizon_of_facing": float(e_a[np.argmin(np.abs(omegas - np.pi / 2))] / e_f),
            }
        )
    return out, summary


def ring_rig(kind: str, r_over_d: float, size: int, max_steps: int):
    return {
        "ring": {"type": kind, "num_lights": 8, "distance": 5.0, "polar_deg": 40.0, "radius": 5.0 * r_over_d},
        "object": {"distance": 5.0, "radius": 1.0},
        "camera": {"size": size},
        "analysis": {"max_steps": max_steps, "tolerance_deg": TOL_DEG},
    }


def threshold(qs, errs, tol=TOL_DEG):
    """R/d where the error crosses ``tol``, log–log interpolation between the bracketing points;
    None if it never crosses (then the bound is the last point below, stated apart)."""
    qs, errs = np.asarray(qs, float), np.asarray(errs, float)
    for i in range(1, len(qs)):
        if errs[i - 1] < tol <= errs[i]:
            t = (math.log(tol) - math.log(errs[i - 1])) / (math.log(errs[i]) - math.log(errs[i - 1]))
            return float(math.exp(math.log(qs[i - 1]) + t * (math.log(qs[i]) - math.log(qs[i - 1]))))
    return None


def plot_summary(path, dev_rows, fit_rows, thresholds, preset):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11.5, 4.4), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    a, b = fig.subplots(1, 2)
    colours = {"sphere": "C0", "disc": "C3"}
    for kind, c in colours.items():
        rows = [r for r in dev_rows if r["light"] == kind]
        q = np.array([r["r_over_d"] for r in rows])
        a.loglog(
            q,
            [100 * r["worst_of_facing"] for r in rows],
            color=c,
            lw=2,
            label=f"{kind}: worst |E_area − E_point| / E_facing (all ω)",
        )
        if kind == "disc":
            a.loglog(
                q,
                [100 * abs(r["axis_relative"]) for r in rows],
                color=c,
                ls="--",
                label="disc: |δ| facing the light (ω = 0), = (R/d)²/(1+(R/d)²)",
            )
        else:
            a.loglog(
                q,
                [100 * r["horizon_of_facing"] for r in rows],
                color=c,
                ls=":",
                label="sphere: E_area/E_facing at ω = 90° (point: 0)",
            )
    a.set_xlabel("R/d (light radius / distance to the surface point)")
    a.set_ylabel("irradiance deviation (% of the facing irradiance)")
    a.set_title("Irradiance: a sphere light deviates only at the horizon,\na disc everywhere", fontsize=9)
    a.grid(True, which="both", alpha=0.3)
    a.legend(fontsize=7)
    for kind, c in colours.items():
        for model, ls, mk in (("point", "-", "o"), ("area", "--", "s")):
            rows = sorted(
                (r for r in fit_rows if r["light"] == kind and r["model"] == model), key=lambda r: r["r_over_d"]
            )
            rows = [r for r in rows if r.get("model_mean_angular_error_deg") is not None]
            if not rows:
                continue
            b.loglog(
                [r["r_over_d"] for r in rows],
                [r["model_mean_angular_error_deg"] for r in rows],
                color=c,
                ls=ls,
                marker=mk,
                ms=4,
                label=f"{kind} lights, fitted with {'point lights' if model == 'point' else 'the true ' + kind + ' model'}",
            )
        t = thresholds.get(kind)
        if t:
            b.axvline(t, color=c, lw=0.8, ls=":")
            up = kind == "sphere"
            b.annotate(
                f"{kind}: {TOL_DEG}° at R/d = {t:.3f}",
                (t, TOL_DEG),
                textcoords="offset points",
                xytext=(4, 6 if up else -14),
                color=c,
                fontsize=8,
            )
    from matplotlib.ticker import FixedLocator, NullFormatter, ScalarFormatter

    b.xaxis.set_major_locator(FixedLocator([0.01, 0.02, 0.05, 0.1, 0.2, 0.5]))
    b.xaxis.set_major_formatter(ScalarFormatter())
    b.xaxis.set_minor_formatter(NullFormatter())
    b.axhline(TOL_DEG, color="k", lw=0.8)
    b.set_xlabel("R/d (light radius / distance to the object centre)")
    b.set_ylabel("mean normal error of the fit (deg)")
    size = fit_rows[0]["size"] if fit_rows else "?"
    b.set_title(f"Fit cost: ring of 8 area lights, sphere object, {size}² ({preset})", fontsize=9)
    b.grid(True, which="both", alpha=0.3)
    b.legend(fontsize=7)
    fig.savefig(path, format="png")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="6 R/d values at 32² (~3 min on 2 cores)")
    ap.add_argument("--repeats", type=int, default=3, help="fits per cell (times: median)")
    ap.add_argument("--plot-only", action="store_true", help="redraw the summary chart from the preset's JSON")
    args = ap.parse_args()
    name = "point_vs_area" if args.quick else "point_vs_area_full"
    if args.plot_only:
        doc = common.read_json(common.RESULTS / f"{name}.json")
        rows = doc["rows"]
        plot_summary(
            common.RESULTS / f"{name}.png",
            [r for r in rows if r["kind"] == "deviation"],
            [r for r in rows if r["kind"] == "fit"],
            doc.get("threshold_r_over_d") or {},
            doc.get("preset"),
        )
        return
    preset = "quick" if args.quick else "full"
    qs = [0.02, 0.05, 0.1, 0.2, 0.35, 0.5] if args.quick else list(np.geomspace(0.01, 0.5, 12))
    size = 32 if args.quick else 48
    max_steps = 30
    res = common.Results(
        name,
        preset,
        tolerance_deg=TOL_DEG,
        seed=SEED,
        setup={
            "deviation": "one light, surface point on its axis at distance d",
            "fit": "sphere r=1 at depth 5, ring of 8 lights 5 from its centre at 40 deg, Lambert "
            "albedo 0.7, noise-free, rendered from the depth map; depth+albedo free, L2, "
            f"structured LM {max_steps} steps; error vs the true depth map's normals",
        },
    )
    t0 = time.perf_counter()

    # 1. deviation maps
    om = np.radians(np.arange(0.0, 160.01, 0.5))
    dmaps, dev_rows = {}, []
    for kind, top in (("sphere", 0.9), ("disc", 1.0)):
        q = np.geomspace(0.01, top, 40)
        dmaps[kind] = (q, *deviation_map(kind, q, om))
        for r in dmaps[kind][2]:
            dev_rows.append(res.add({**r, "seed": SEED}))
    print(f"deviation maps in {time.perf_counter() - t0:.1f} s", flush=True)
    for kind in ("sphere", "disc"):
        q, _, rows = dmaps[kind]
        for target in (0.01, 0.1, 0.5):
            i = int(np.argmin(np.abs(q - target)))
            r = rows[i]
            print(
                f"  {kind:6s} R/d {r['r_over_d']:.3f}: worst deviation {100 * r['worst_of_facing']:.3f}% of facing, "
                f"on axis {100 * r['axis_relative']:+.3f}%, |δ| for ω ≤ 60° ≤ {100 * r['worst_relative_60deg']:.3g}%"
            )
    R.plot_deviation(
        common.RESULTS / "point_vs_area_deviation.png",
        [
            (f"{kind} light, surface point on its axis", np.degrees(om), dmaps[kind][0], dmaps[kind][1])
            for kind in ("sphere", "disc")
        ],
        "Irradiance deviation of an area light from its point light: δ over the normal's angle and R/d",
    )

    # 2. fit cost
    fit_rows = []
    for kind in ("sphere", "disc"):
        for q in qs:
            raw = ring_rig(kind, float(q), size, max_steps)
            rig = R.rig_from_dict(raw, "point_vs_area")
            lights = R.rig_lights(rig)
            rendered = R.render_rig_sphere(rig, lights)
            for model in ("point", "area"):
                scene, cfg = R.rig_fit_scene(rig, lights, None if model == "point" else lights, rendered)
                row = common.run_fit(scene, cfg, repeats=args.repeats)
                if row.get("failed") and not str(row["failed"]).startswith("exception"):
                    # common's failure threshold is about solvers; a large error is this benchmark's result
                    row["note"] = row.pop("failed")
                row["fitted_model"] = row.pop("model", None)
                row = {
                    "kind": "fit",
                    "light": kind,
                    "model": model,
                    "r_over_d": float(q),
                    "size": size,
                    "num_lights": 8,
                    "seed": SEED,
                    "config": raw,
                    **row,
                }
                fit_rows.append(res.add(row))
                print(
                    f"  fit {kind:6s} R/d {q:.3f} {model:5s} model: error {common.fmt(row.get('model_mean_angular_error_deg'), '.3f')}° "
                    f"(median {common.fmt(row.get('median_angular_error_deg'), '.3f')}° vs analytic), fit {common.fmt(row.get('fit_s'))} s, "
                    f"compile {common.fmt(row.get('compile_s'))} s  {row.get('failed') or ''}",
                    flush=True,
                )
    thresholds, below = {}, {}
    for kind in ("sphere", "disc"):
        rows = sorted(
            (r for r in fit_rows if r["light"] == kind and r["model"] == "point"), key=lambda r: r["r_over_d"]
        )
        e = [r.get("model_mean_angular_error_deg") for r in rows]
        ok = [r["r_over_d"] for r, x in zip(rows, e) if x is not None and x < TOL_DEG]
        thresholds[kind] = threshold([r["r_over_d"] for r in rows], e) if None not in e else None
        below[kind] = max(ok) if ok else None
        print(
            f"{kind}: the point model is within {TOL_DEG}° below R/d ≈ {common.fmt(thresholds[kind], '.3f')} "
            f"(largest measured R/d within: {common.fmt(below[kind], '.3f')})"
        )
    res.doc["threshold_r_over_d"] = thresholds
    res.doc["largest_measured_r_over_d_within_tolerance"] = below
    res.save()
    plot_summary(common.RESULTS / f"{name}.png", dev_rows, fit_rows, thresholds, preset)
    print(f"wrote {res.path}, {name}.png, point_vs_area_deviation.png in {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
