"""Speed against accuracy: every fitting method on the same synthetic residuals, in one run.

    python benchmarks/speed_accuracy.py --quick    # 64²: baseline, sfs_jax LM (point, sphere,
                                                   # Blinn–Phong, coarse-to-fine), the optimistix
                                                   # solvers, scipy_trf (jaxopt_lm: full preset)
    python benchmarks/speed_accuracy.py            # 64², 128², 256², 512², all variants; a method is
                                                   # skipped at a size where its last row predicts
                                                   # more than --budget s (300 s; ~1 h on 2 cores)

Scene: the synthetic sphere (``data.scene: sphere``, blob albedo, 8 lights on a ring 5 units
from the object, noise-free), L2 data term, the fit started from least squares + integration.
Methods: least squares + integration (``fit.refine: false``); sfs_jax's structured LM with
point and with sphere lights (radius 0.5, known), Lambert and Blinn–Phong (specular strength and
shininess free), with and without coarse-to-fine (``fit.coarse_to_fine``, down to a 16² coarsest level, when the key exists); every
``fit.solver`` (lm_generic, gauss_newton, dogleg, jaxopt_lm, scipy_trf — scipy ``least_squares``
TRF with the exact sparse Jacobian) on the point/Lambert problem.

Writes ``benchmarks/results/speed_accuracy.json`` (rows: method, size, median fit time of
``--repeats`` post-compile runs, the LS-initialisation time, compile time apart, steps, mean
angular error against the true normals and against the true depth map's own normals, depth
relative RMSE) and ``speed_accuracy.png`` (error against wall time, log–log, per size).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402

BASE_DATA = dict(common.SPHERE_BLOBS)
SPHERE = {"light_type": "sphere", "light_radius": 0.5}
BP_DATA = {"reflectance": "blinn_phong", "specular": 0.5, "shininess": 30.0}
BP_MODEL = {"reflectance": "blinn_phong"}

#: (label, family, data overrides, model, fit); family groups the markers in the chart
VARIANTS = [
    ("LS + integration", "baseline", {}, {}, {"refine": False}),
    ("lm point Lambert", "sfs_jax lm", {}, {}, {"solver": "lm"}),
    ("lm sphere Lambert", "sfs_jax lm", SPHERE, {}, {"solver": "lm"}),
    ("lm point Blinn-Phong", "sfs_jax lm", BP_DATA, BP_MODEL, {"solver": "lm"}),
    ("lm sphere Blinn-Phong", "sfs_jax lm", {**SPHERE, **BP_DATA}, BP_MODEL, {"solver": "lm"}),
    ("lm_generic point Lambert", "optimistix", {}, {}, {"solver": "lm_generic"}),
    ("gauss_newton point Lambert", "optimistix", {}, {}, {"solver": "gauss_newton"}),
    ("dogleg point Lambert", "optimistix", {}, {}, {"solver": "dogleg"}),
    ("jaxopt_lm point Lambert", "jaxopt", {}, {}, {"solver": "jaxopt_lm"}),
    ("scipy_trf point Lambert", "scipy", {}, {}, {"solver": "scipy_trf"}),
]


def c2f_levels(size: int) -> int:
    """Coarse-to-fine levels down to a 16² coarsest level (64²: 2, 512²: 5)."""
    return max(1, (size // 16).bit_length() - 1)


#: the quick preset leaves out jaxopt_lm (over 5 min for its warm-up and first fit at 64² here) and
#: the Blinn–Phong fit with sphere lights
QUICK = {
    "sizes": [64],
    "labels": {
        "LS + integration",
        "lm point Lambert",
        "lm sphere Lambert",
        "lm point Blinn-Phong",
        "lm_generic point Lambert",
        "gauss_newton point Lambert",
        "dogleg point Lambert",
        "scipy_trf point Lambert",
    },
}


def over_budget(last, size: int, budget: float) -> str | None:
    """Why a method's row at ``size`` is skipped, or None: its row at a smaller size (``last``:
    (size, wall s of that whole row — warm-up, repeats, compile)) scaled by the pixel count (a
    lower bound: no method here grows slower than the pixels) exceeds ``budget`` seconds."""
    if last is None or budget <= 0:
        return None
    n, wall = last
    expect = wall * (size / n) ** 2
    if expect <= budget:
        return None
    return (
        f"over the per-row budget of {budget:.0f} s: its {n}² row took {wall:.0f} s, so ≥ {expect:.0f} s expected "
        f"at {size}² (rerun with a larger --budget to include it)"
    )


def coarse_to_fine_key() -> str | None:
    """The config key of coarse-to-fine fitting, if this version has one."""
    from sfs_jax.config import FitConfig

    for k in ("coarse_to_fine", "pyramid_levels", "levels"):
        if k in FitConfig.model_fields:
            return k
    return None


def variants(quick: bool):
    out = [v for v in VARIANTS if not quick or v[0] in QUICK["labels"]]
    key = coarse_to_fine_key()
    c2f = []
    for label, fam, d, m, f in out:
        if fam == "sfs_jax lm":
            c2f.append((label + " c2f", fam + " c2f", d, m, {**f, key: "auto"} if key else None))
    return out + (c2f if not quick else c2f[:1]), key


def plot(rows, path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in rows if not r.get("skipped") and r.get("solve_s") is not None]  # failed fits too, marked
    sizes = sorted({r["size"] for r in ok})
    labels = sorted(
        {r["label"] for r in ok},
        key=lambda s: [v[0] for v in VARIANTS].index(s.replace(" c2f", "")) + (0.5 if "c2f" in s else 0),
    )
    markers = "osD^v<>pP*hX"
    cmap = plt.get_cmap("viridis")
    fig, axes = plt.subplots(1, 3, figsize=(17, 6.4), gridspec_kw={"width_ratios": [1, 1, 0.8]})
    for ax, key, ylab in (
        (axes[0], "model_mean_angular_error_deg", "mean angular error vs true depth map's normals (°)"),
        (axes[1], "depth_rel_rmse", "depth relative RMSE"),
    ):
        for i, lab in enumerate(labels):
            for j, s in enumerate(sizes):
                rr = [r for r in ok if r["label"] == lab and r["size"] == s and r.get(key)]
                if not rr:
                    continue
                bad = any(r.get("failed") for r in rr)
                ax.scatter(
                    [r["solve_s"] for r in rr],
                    [r[key] for r in rr],
                    marker=markers[i % len(markers)],
                    s=60,
                    color=cmap(j / max(len(sizes) - 1, 1)),
                    edgecolor="red" if bad else "k",
                    linewidth=2.0 if bad else 0.5,
                    label=(lab + (" (failed: " + rr[0]["failed"] + ")" if bad else "")) if j == 0 else None,
                    zorder=3,
                )
        for j, s in enumerate(sizes):  # the Pareto front of each size
            pts = sorted((r["solve_s"], r[key]) for r in ok if r["size"] == s and r.get(key) and not r.get("failed"))
            front, best = [], float("inf")
            for t, e in pts:
                if e < best:
                    front.append((t, e))
                    best = e
            if front:
                ax.step(
                    *zip(*front),
                    where="post",
                    color=cmap(j / max(len(sizes) - 1, 1)),
                    lw=1,
                    alpha=0.7,
                    label=f"Pareto front {s}²",
                )
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("wall time per fit, LS start + solve (s, median; compile apart)")
        ax.set_ylabel(ylab)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_title("accuracy against time (lower left is better; red edge = failed)")
    axes[1].set_title("depth error against time")
    h, l = axes[0].get_legend_handles_labels()
    fig.legend(h, l, fontsize=8, loc="lower center", ncol=4, frameon=False)
    ax = axes[2]
    comp = [(r["label"], r["size"], r.get("compile_s") or 0.0) for r in ok if r["method"] != "baseline"]
    names = [f"{lab} {s}²" for lab, s, _ in comp]
    ax.barh(
        range(len(comp)),
        [c for *_, c in comp],
        color=[cmap(sizes.index(s) / max(len(sizes) - 1, 1)) for _, s, _ in comp],
    )
    ax.set_yticks(range(len(comp)))
    ax.set_yticklabels(names, fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel("compile s (first fit; cache hit ≈ s)")
    ax.set_title("compile time")
    ax.grid(True, axis="x", alpha=0.3)
    fig.suptitle("speed_accuracy: synthetic sphere, 8 lights, noise-free, L2; colour = image size", fontsize=10)
    fig.tight_layout(rect=(0, 0.14, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="64² and the main variants only")
    ap.add_argument("--sizes", type=int, nargs="*")
    ap.add_argument("--repeats", type=int, default=3, help="post-compile fits per row (median; at least 3)")
    ap.add_argument("--only", nargs="*", help="labels to run (default: the preset's)")
    ap.add_argument("--out", type=Path, default=common.RESULTS / "speed_accuracy.json")
    ap.add_argument(
        "--append",
        action="store_true",
        help="keep the rows already in --out (another run's; each row says its run_started)",
    )
    ap.add_argument(
        "--budget",
        type=float,
        default=300.0,
        help="seconds one row (a method at one size: warm-up, repeats, compile) may take; a method whose "
        "smaller-size row, scaled by the pixel count, would exceed it is skipped at the larger sizes, "
        "the reason in its row (0: no budget)",
    )
    ap.add_argument("--preset", help=argparse.SUPPRESS)  # the preset's name, for the per-size processes
    ap.add_argument("--plot-only", action="store_true", help="redraw the chart from the JSON")
    args = ap.parse_args(argv)
    if args.plot_only:
        return plot(common.read_json(args.out)["rows"], args.out.with_suffix(".png"))
    if args.repeats < 3:
        ap.error("--repeats must be at least 3 (the figures are medians)")
    sizes = args.sizes or (QUICK["sizes"] if args.quick else [64, 128, 256, 512])
    preset = args.preset or ("quick" if args.quick else ("custom" if (args.only or args.sizes) else "full"))
    if len(sizes) > 1:
        # one process per size, each appending its rows: one process that compiled every
        # variant at every size ran out of memory mappings (LLVM "Cannot allocate memory", then
        # a segfault) while compiling the coarse-to-fine fits at 256²
        for i, size in enumerate(sizes):
            cmd = [
                sys.executable,
                str(Path(__file__).resolve()),
                "--sizes",
                str(size),
                "--repeats",
                str(args.repeats),
                "--budget",
                str(args.budget),
                "--out",
                str(args.out),
                "--preset",
                preset,
            ]
            cmd += ["--quick"] if args.quick else []
            cmd += ["--only", *args.only] if args.only else []
            cmd += ["--append"] if (i > 0 or args.append) else []
            subprocess.run(cmd, check=True)
        return None
    common.setup_jax()
    vs, key = variants(args.quick)
    if args.only:  # in the order given
        vs = [v for lab in args.only for v in vs if v[0] == lab]
    res = common.Results("speed_accuracy", preset, args.out, sizes=sizes, base_data=BASE_DATA, coarse_to_fine_key=key)
    runs = [{"started": res.doc["started"], "preset": preset, "sizes": sizes, "labels": [v[0] for v in vs]}]
    if args.append and args.out.is_file():
        # add this run's rows to an earlier run's file; rows of the same (label, size) are replaced
        old = common.read_json(args.out)
        redo = {(v[0], s) for v in vs for s in sizes}
        res.rows.extend(
            {"run_started": old.get("started"), **r} for r in old["rows"] if (r.get("label"), r.get("size")) not in redo
        )
        runs = (
            old.get("runs", [{"started": old.get("started"), "preset": old.get("preset"), "wall_s": old.get("wall_s")}])
            + runs
        )
        res.doc["preset"] = "+".join(dict.fromkeys(str(r.get("preset")) for r in runs))
    res.doc["runs"] = runs
    # label → (size, wall time) of its row at the largest smaller size, from the rows this run appends to
    last_wall = {}
    for r in sorted(res.rows, key=lambda r: r.get("size") or 0):
        if r.get("row_wall_s") and r.get("size") and r["size"] < min(sizes):
            last_wall[r["label"]] = (r["size"], r["row_wall_s"])
    for size in sizes:
        for label, fam, d, m, f in vs:
            over = over_budget(last_wall.get(label), size, args.budget)
            if over:
                res.add(
                    {"label": label, "family": fam, "size": size, "skipped": over, "run_started": res.doc["started"]}
                )
                print(f"{label} {size}²: skipped ({over})", flush=True)
                continue
            if f is None:
                res.add(
                    {
                        "label": label,
                        "family": fam,
                        "size": size,
                        "skipped": "coarse-to-fine is not built yet: sfs_jax.config has no fit.coarse_to_fine key",
                    }
                )
                print(f"{label} {size}²: skipped (no coarse-to-fine key)", flush=True)
                continue
            if f.get(key) == "auto":
                f = {**f, key: c2f_levels(size)}
            row = common.synthetic_fit(
                {**BASE_DATA, **d, "size": size}, m, f, {"data": "l2"}, repeats=args.repeats, label=label, family=fam
            )
            row["run_started"] = res.doc["started"]
            res.add(row)
            runs[-1]["wall_s"] = res.doc["wall_s"]
            common.print_row(row)
    # ratios measured in this run, on the same residuals
    ratios = []
    for size in sorted({r["size"] for r in res.rows if r.get("size")}):
        by = {r["label"]: r for r in res.rows if r["size"] == size and r.get("fit_s")}
        ref = by.get("lm point Lambert")
        for lab, r in by.items():
            if (
                ref
                and lab != "lm point Lambert"
                and r["method"] != "baseline"
                and r.get("run_started") == ref.get("run_started")
            ):  # one run, same residuals
                ratios.append({"size": size, "label": lab, "fit_time_ratio_to_lm": r["fit_s"] / ref["fit_s"]})
                print(f"{size}²: {lab} / lm point Lambert fit-time ratio {r['fit_s'] / ref['fit_s']:.2f}")
    res.doc["ratios_to_lm"] = ratios
    res.save()
    plot(res.rows, args.out.with_suffix(".png"))
    print(f"wrote {args.out} and {args.out.with_suffix('.png')} in {res.doc['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
