"""The floor: how close the fitter runs to the model's own evaluation cost.

    python benchmarks/floor.py --quick     # residuals at 64², 128², 256²; an lm fit at 64² (~1–2 min)
    python benchmarks/floor.py             # residuals at 64² … 512², lm fits at 64² … 256²

For each problem (synthetic sphere, 8 lights; point or sphere lights, Lambert or Blinn–Phong)
the energy's residual function ``sfs_jax.energy.residuals`` — exactly what every solver
evaluates — is timed forward and forward + VJP (w.r.t. the free depth and albedo), after
compilation, median of ``--repeats`` runs, and reported per pixel·light.  Then every fit is
expressed in forward+VJP equivalents: fit time / (forward + VJP time) of its own problem, in
total and per step.  The lm fits are run here (same run, same residuals); the rows of
``speed_accuracy.json``, when present, are converted too (that file's own run, same machine:
the ``source`` field says which).  Writes ``benchmarks/results/floor.json`` and ``floor.png``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402

BASE = dict(common.SPHERE_BLOBS)
PROBLEMS = {
    "point Lambert": ({}, {}),
    "sphere Lambert": ({"light_type": "sphere", "light_radius": 0.5}, {}),
    "point Blinn-Phong": (
        {"reflectance": "blinn_phong", "specular": 0.5, "shininess": 30.0},
        {"reflectance": "blinn_phong"},
    ),
    "sphere Blinn-Phong": (
        {"light_type": "sphere", "light_radius": 0.5, "reflectance": "blinn_phong", "specular": 0.5, "shininess": 30.0},
        {"reflectance": "blinn_phong"},
    ),
}


def problem_of(data: dict, model: dict):
    """The fit's own problem (cropped to the mask, LS start) and its free depth + albedo."""
    import jax.numpy as jnp

    from sfs_jax.fitting.light_model import model_lights
    from sfs_jax.fitting.problem import as_dtype, build_problem
    from sfs_jax.fitting.pyramid import crop_to_mask
    from sfs_jax.fitting.start import initial_params
    from sfs_jax.synthetic import OBJECT_DEPTH

    # the start at a stated working distance (the generator's object distance), never the truth's
    scene, cfg, _ = common.scene_and_config(data, model, {"init_depth": OBJECT_DEPTH}, {"data": "l2"})
    scene, _ = crop_to_mask(scene)
    lights = as_dtype(model_lights(scene.lights, cfg.model.light, cfg.model.light_radius_init), jnp.float32)
    template, _ = initial_params(scene.inputs(), cfg, lights)
    template = as_dtype(template, jnp.float32)
    names = ("depth", "albedo")
    problem = build_problem(scene, cfg, template, names)
    free = {n: problem.init_raw[n] for n in names}
    return problem, free, scene


def time_residuals(data: dict, model: dict, repeats: int) -> dict:
    import equinox as eqx
    import jax

    from sfs_jax.energy import residuals

    problem, free, scene = problem_of(data, model)

    @eqx.filter_jit
    def fwd(free, problem):
        return residuals(free, problem)

    @eqx.filter_jit
    def fwd_vjp(free, problem):
        r, pull = jax.vjp(lambda f: residuals(f, problem), free)
        return r, pull(r)

    c_f, t_f, runs_f = common.time_fn(fwd, free, problem, repeats=repeats)
    c_v, t_v, runs_v = common.time_fn(fwd_vjp, free, problem, repeats=repeats)
    h, w = problem.mask.shape
    k = problem.images.shape[0]
    px_lights = h * w * k
    return {
        "fit_grid": [h, w],
        "num_lights": k,
        "mask_pixels": int(problem.mask.sum()),
        "compile_forward_s": c_f,
        "compile_forward_vjp_s": c_v,
        "forward_s": t_f,
        "forward_vjp_s": t_v,
        "forward_runs_s": runs_f,
        "forward_vjp_runs_s": runs_v,
        "forward_ns_per_pixel_light": 1e9 * t_f / px_lights,
        "forward_vjp_ns_per_pixel_light": 1e9 * t_v / px_lights,
    }


def _key(size, problem):
    return f"{size}|{problem}"


def problem_name(row) -> str | None:
    """Which PROBLEMS entry a speed_accuracy row solved."""
    d = row.get("config", {}).get("data", {})
    light = "sphere" if d.get("light_type") == "sphere" else "point"
    refl = "Blinn-Phong" if d.get("reflectance") == "blinn_phong" else "Lambert"
    return f"{light} {refl}"


def plot(doc, path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rows = doc["rows"]
    fw = [r for r in rows if r["kind"] == "residuals" and not r.get("failed")]
    fits = [r for r in rows if r["kind"] == "fit" and r.get("equivalents")]
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.8), gridspec_kw={"width_ratios": [1, 1.3]})
    ax = axes[0]
    for name in PROBLEMS:
        pr = sorted((r for r in fw if r["problem"] == name), key=lambda r: r["size"])
        if not pr:
            continue
        px = [r["size"] ** 2 for r in pr]
        (l,) = ax.loglog(px, [r["forward_vjp_ns_per_pixel_light"] for r in pr], "o-", label=f"{name} forward+VJP")
        ax.loglog(
            px,
            [r["forward_ns_per_pixel_light"] for r in pr],
            "s--",
            color=l.get_color(),
            alpha=0.6,
            label=f"{name} forward",
        )
    ax.set_xlabel("pixels (image size²)")
    ax.set_ylabel("ns per pixel·light (median)")
    ax.set_title("the model's own cost: residuals forward and forward+VJP")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    ax = axes[1]
    fits = sorted(fits, key=lambda r: (r["size"], r["label"]))
    names = [f"{r['label']} {r['size']}²{' *' if r['source'] != 'this run' else ''}" for r in fits]
    y = np.arange(len(fits))
    ax.barh(
        y,
        [r["equivalents"] for r in fits],
        color=["tab:blue" if r["source"] == "this run" else "tab:gray" for r in fits],
    )
    for yi, r in zip(y, fits):
        ax.text(
            r["equivalents"],
            yi,
            f" {r['equivalents']:.0f} ({r['equivalents_per_step']:.1f}/step)",
            va="center",
            fontsize=7,
        )
    ax.set_yticks(y)
    ax.set_yticklabels(names, fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel("fit time ÷ one forward+VJP of its own residuals (per LM step in brackets)")
    ax.set_title("fit cost in forward+VJP equivalents (* = speed_accuracy.json's run)")
    ax.grid(True, axis="x", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", type=Path, default=common.RESULTS / "floor.json")
    ap.add_argument("--speed-accuracy", type=Path, default=common.RESULTS / "speed_accuracy.json")
    ap.add_argument("--plot-only", action="store_true", help="redraw the chart from the JSON")
    args = ap.parse_args(argv)
    if args.plot_only:
        return plot(common.read_json(args.out), args.out.with_suffix(".png"))
    if args.repeats < 3:
        ap.error("--repeats must be at least 3 (the figures are medians)")
    common.setup_jax()
    sizes = [64, 128, 256] if args.quick else [64, 128, 256, 512]
    fit_sizes = [64] if args.quick else [64, 128, 256]
    sa = common.read_json(args.speed_accuracy) if args.speed_accuracy.is_file() else None
    sa_rows = [r for r in (sa or {}).get("rows", []) if r.get("fit_s") and r.get("method") != "baseline"]
    wanted = {(s, "point Lambert") for s in sizes} | {(s, "point Lambert") for s in fit_sizes}
    wanted |= {(r["size"], problem_name(r)) for r in sa_rows}
    if args.quick:  # the other problems at 64² only
        wanted |= {(64, p) for p in PROBLEMS}
    res = common.Results(
        "floor",
        "quick" if args.quick else "full",
        args.out,
        base_data=BASE,
        speed_accuracy_source=str(args.speed_accuracy) if sa else None,
    )
    floor = {}
    for size, name in sorted(wanted):
        d, m = PROBLEMS[name]
        try:
            row = {
                "kind": "residuals",
                "problem": name,
                "size": size,
                **time_residuals({**BASE, **d, "size": size}, m, args.repeats),
            }
        except Exception as e:  # noqa: BLE001
            row = {"kind": "residuals", "problem": name, "size": size, "failed": f"{type(e).__name__}: {e}"[:300]}
        row["config"] = {"data": {**BASE, **d, "size": size}, "model": m}
        row["seed"] = BASE["seed"]
        res.add(row)
        floor[_key(size, name)] = row
        print(
            f"{name:>20} {size:4d}²: forward {common.fmt(row.get('forward_s'))} s, fwd+VJP "
            f"{common.fmt(row.get('forward_vjp_s'))} s, {common.fmt(row.get('forward_vjp_ns_per_pixel_light'))} "
            f"ns/(px·light)  {row.get('failed') or ''}",
            flush=True,
        )

    def convert(fit_row, source):
        fl = floor.get(_key(fit_row["size"], problem_name(fit_row)))
        out = {
            "kind": "fit",
            "source": source,
            "label": fit_row.get("label"),
            "size": fit_row["size"],
            "problem": problem_name(fit_row),
            "solver": fit_row.get("solver"),
            "fit_s": fit_row.get("fit_s"),
            "steps": fit_row.get("steps"),
            "failed": fit_row.get("failed"),
        }
        if fl and fl.get("forward_vjp_s") and fit_row.get("fit_s"):
            out["forward_vjp_s"] = fl["forward_vjp_s"]
            out["equivalents"] = fit_row["fit_s"] / fl["forward_vjp_s"]
            out["equivalents_per_step"] = out["equivalents"] / max(fit_row.get("steps") or 1, 1)
        return out

    for size in fit_sizes:
        fr = common.synthetic_fit(
            {**BASE, "size": size}, {}, {"solver": "lm"}, {"data": "l2"}, repeats=3, label="lm point Lambert"
        )
        row = convert(fr, "this run")
        row["fit_row"] = {
            k: fr.get(k)
            for k in ("fit_s", "compile_s", "fit_runs_s", "stages", "mean_angular_error_deg", "config", "seed")
        }
        res.add(row)
        print(
            f"lm point Lambert {size}²: fit {common.fmt(row.get('fit_s'))} s = {common.fmt(row.get('equivalents'), '.0f')} "
            f"forward+VJP ({common.fmt(row.get('equivalents_per_step'), '.1f')} per step)",
            flush=True,
        )
    for r in sa_rows:
        row = convert(r, f"speed_accuracy.json ({sa.get('started')})")
        res.add(row)
        print(
            f"{row['label']} {row['size']}²: {common.fmt(row.get('equivalents'), '.0f')} forward+VJP "
            f"({common.fmt(row.get('equivalents_per_step'), '.1f')} per step)",
            flush=True,
        )
    res.save()
    plot(res.doc, args.out.with_suffix(".png"))
    print(f"wrote {args.out} and {args.out.with_suffix('.png')} in {res.doc['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
