"""Rewrite the README's benchmark section from ``benchmarks/results/*.json`` (no hand-typed
figures): for every result file a heading, one line on what its chart shows, the chart (the
PNG of the same name, when present), where and how it was measured, and a table generated from
its rows.

    python benchmarks/report.py [--readme README.md] [--results benchmarks/results] [--check]

The section lies between ``<!-- benchmarks:start -->`` and ``<!-- benchmarks:end -->``; when
the markers are missing they are added as a "## Benchmarks" section before "## Known
limitations" (or at the end).  Everything outside the markers is kept byte for byte.
``--check`` prints the section and writes nothing.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
START, END = "<!-- benchmarks:start -->", "<!-- benchmarks:end -->"

#: the order of the sections, and what each chart shows (one line)
KNOWN = {
    "speed_accuracy": ("Speed against accuracy",
                       "Mean angular error (against the true depth map's own normals) and depth error against wall "
                       "time per fit for every method on the same residuals; compile time apart on the right."),
    "scaling": ("Cost growth",
                "Fit time, compile time and peak memory of the lm fit against pixel count and number of images "
                "(log–log, fitted exponent in the legend; one fresh process per point). Peak RSS includes XLA "
                "compilation: a point whose program came from the persistent cache (compile s small) peaks lower than "
                "one compiled afresh, so at these sizes memory tracks compilation more than the image."),
    "scaling_64-256": ("Cost growth to 256²",
                       "The same scaling measurement at 64², 128², 256² (the first quick preset, before 256² — 8 min on "
                       "its own here — moved to the full preset)."),
    "stability": ("Where each method fails",
                  "Mean angular error over pairs of scene/fit settings; hatched cells failed (NaN, exception, "
                  "divergence or error > 5°)."),
    "floor": ("The floor: fit cost in model evaluations",
              "Forward and forward+VJP cost of the energy's residuals per pixel·light, and each fit's time expressed "
              "in forward+VJP evaluations of its own residuals."),
    "point_vs_area": ("Point against area lights",
                      "Point-light against area-light models (written by benchmarks/point_vs_area.py)."),
    "fit_speed": ("Fit speed (structured LM against scipy TRF)", "The older fit_speed table (benchmarks/fit_speed.py)."),
    "forward": ("Forward model", "Forward and forward+VJP render time (benchmarks/forward.py)."),
    "real_data": ("Real data", "Least squares against the fit on the shared real captures (benchmarks/real_data.py)."),
}

#: columns of each known table: (header, row key or callable, format)
COLUMNS = {
    "speed_accuracy": [("method", "label", "s"), ("size", "size", "d"), ("fit s (median)", "fit_s", ".3g"),
                       ("LS start s", "init_s", ".2g"), ("compile s", "compile_s", ".3g"), ("steps", "steps", "d"),
                       ("mean err °", "mean_angular_error_deg", ".3f"),
                       ("err vs model °", "model_mean_angular_error_deg", ".2e"),
                       ("depth rel RMSE", "depth_rel_rmse", ".2e"), ("status", "_status", "s")],
    "scaling": [("axis", "axis", "s"), ("size", "size", "d"), ("images", "num_lights", "d"),
                ("mask px", "mask_pixels", "d"), ("fit s (median)", "fit_s", ".3g"), ("compile s", "compile_s", ".3g"),
                ("steps", "steps", "d"), ("peak RSS MiB", "peak_rss_mb", ".0f"),
                ("RSS before fit MiB", "rss_before_fit_mb", ".0f"), ("mean err °", "mean_angular_error_deg", ".3f"),
                ("status", "_status", "s")],
    "stability": [("sweep", "sweep", "s"), ("panel", "panel", "s"), ("x", "_x", "s"), ("y", "_y", "s"),
                  ("mean err °", "mean_angular_error_deg", ".3g"), ("depth rel RMSE", "depth_rel_rmse", ".2e"),
                  ("fit s", "fit_s", ".3g"), ("status", "_status", "s")],
    "floor": [("kind", "kind", "s"), ("problem / fit", "_what", "s"), ("size", "size", "d"),
              ("forward ms", "_fwd_ms", ".3g"), ("fwd+VJP ms", "_vjp_ms", ".3g"),
              ("fwd+VJP ns/(px·light)", "forward_vjp_ns_per_pixel_light", ".3g"), ("fit s", "fit_s", ".3g"),
              ("fwd+VJP equivalents", "equivalents", ".0f"), ("per step", "equivalents_per_step", ".1f"),
              ("source", "source", "s")],
    "real_data": [("run", "name", "s"), ("images", "images", "d"), ("width", "width", "d"), ("height", "height", "d"),
                  ("light", "light", "s"), ("LS mean °", "baseline_mean_deg", ".3f"), ("fit mean °", "mean_deg", ".3f"),
                  ("fit median °", "median_deg", ".3f"), ("fit s", "fit_s", ".3g"), ("compile s", "compile_s", ".3g"),
                  ("steps", "steps", "d")],
    "forward": [("size", "size", "d"), ("lights", "lights", "d"), ("lobe", "lobe", "s"), ("dtype", "dtype", "s"),
                ("forward ms", "_fwd_ms", ".3g"), ("fwd+VJP ms", "_vjp_ms", ".3g"),
                ("fwd s/(Mpx·light)", "forward_s_per_mpx_light", ".3g"),
                ("fwd+VJP s/(Mpx·light)", "forward_vjp_s_per_mpx_light", ".3g"), ("timestamp", "timestamp", "s")],
}


def _status(r):
    if r.get("skipped"):
        return f"gap: {r['skipped']}"
    if r.get("failed"):
        return f"**failed** ({r['failed']})"
    return "ok"


def _value(r, key):
    if callable(key):
        return key(r)
    if key == "_status":
        return _status(r)
    if key == "_x":
        return f"{r.get('x_name')} = {r.get('x')}"
    if key == "_y":
        return f"{r.get('y_name')} = {r.get('y')}"
    if key == "_what":
        return r.get("problem") if r.get("kind") == "residuals" else f"{r.get('label')}"
    if key == "_fwd_ms":
        return None if r.get("forward_s") is None else 1e3 * r["forward_s"]
    if key == "_vjp_ms":
        return None if r.get("forward_vjp_s") is None else 1e3 * r["forward_vjp_s"]
    return r.get(key)


def _fmt(v, spec):
    if v is None:
        return "–"
    if isinstance(v, float) and not math.isfinite(v):
        return "–"
    if spec == "d":
        try:
            return str(int(v))
        except (TypeError, ValueError):
            return str(v)
    if spec == "s":
        return str(v).replace("|", "\\|").replace("\n", " ")
    try:
        return format(float(v), spec)
    except (TypeError, ValueError):
        return str(v).replace("|", "\\|")


def table(rows, columns) -> str:
    lines = ["| " + " | ".join(h for h, _, _ in columns) + " |", "| " + " | ".join("---" for _ in columns) + " |"]
    for r in rows:
        lines.append("| " + " | ".join(_fmt(_value(r, k), f) for _, k, f in columns) + " |")
    return "\n".join(lines)


def generic_columns(rows, limit: int = 10):
    """Scalar keys present in most rows (for result files this script does not know)."""
    counts: dict = {}
    for r in rows:
        for k, v in r.items():
            if isinstance(v, (str, int, float, bool)) or v is None:
                counts[k] = counts.get(k, 0) + 1
    keys = [k for k, c in counts.items() if c >= max(1, len(rows) // 2)][:limit]
    out = []
    for k in keys:
        vals = [r.get(k) for r in rows if r.get(k) is not None]
        spec = ".4g" if vals and all(isinstance(v, float) for v in vals) else "s"
        if vals and all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
            spec = "d"
        out.append((k, k, spec))
    return out


def load(path: Path) -> dict:
    doc = json.loads(path.read_text())
    if isinstance(doc, list):
        doc = {"benchmark": path.stem, "rows": doc}
    doc.setdefault("rows", [])
    return doc


def machine_line(doc) -> str:
    m = doc.get("machine")
    rows = doc.get("rows") or []
    if not isinstance(m, dict) and rows and isinstance(rows[0], dict):
        m = rows[0].get("machine") if isinstance(rows[0].get("machine"), dict) else rows[0]
    if not isinstance(m, dict):
        m = {k: doc.get(k) for k in ("processor", "machine", "cpus", "jax", "backend")}
    cpu = m.get("cpu") or m.get("processor") or m.get("machine")
    cores = m.get("cores_usable") or m.get("cores") or m.get("cpus")
    parts = [f"{cpu}, {cores} cores" if cpu else None,
             m.get("backend") and f"backend {m.get('backend')}",
             m.get("load_avg_1min") is not None and f"load average {m['load_avg_1min']:.1f} at the start",
             ", ".join(f"{k} {m[k]}" for k in ("jax", "optimistix", "scipy") if m.get(k)) or None,
             doc.get("preset") and f"preset `{doc['preset']}`",
             doc.get("started") or doc.get("date"),
             (("runs: " + ", ".join(f"{r.get('started')} {r.get('preset')} {r.get('wall_s') or 0:.0f} s" for r in doc["runs"]))
              if len(doc.get("runs") or []) > 1 else (doc.get("wall_s") and f"script wall time {doc['wall_s']:.0f} s")),
             m.get("git_commit") and f"commit {m['git_commit']}"
             + (f" with uncommitted changes in {', '.join(m['git_dirty'])}" if m.get("git_dirty") else "")]
    return "Measured on " + "; ".join(p for p in parts if p) + "."


def summary(name, doc) -> list:
    """A few generated sentences of figures (ratios, exponents, failures)."""
    rows = doc.get("rows", [])
    out = []
    if name == "speed_accuracy":
        for s in sorted({r["size"] for r in rows if r.get("size")}):
            by = {r["label"]: r for r in rows if r.get("size") == s and r.get("fit_s")}
            a, b = by.get("lm point Lambert"), by.get("scipy_trf point Lambert")
            if a and b and a.get("run_started") == b.get("run_started"):
                out.append(f"{s}²: scipy_trf / lm fit-time ratio {b['fit_s'] / a['fit_s']:.2f} "
                           f"({b['fit_s']:.3g} s against {a['fit_s']:.3g} s).")
            c, p = by.get("lm point Lambert c2f"), a
            if c and p and c.get("run_started") == p.get("run_started"):
                out.append(f"{s}²: lm with coarse-to-fine {c['fit_s']:.3g} s, "
                           f"{c.get('mean_angular_error_deg') or float('nan'):.3g}° ({_status(c)}); "
                           f"without {p['fit_s']:.3g} s, {p.get('mean_angular_error_deg') or float('nan'):.3g}°.")
        gaps = sorted({r["label"] for r in rows if r.get("skipped")})
        if gaps:
            out.append("Gaps (not measured): " + ", ".join(gaps) + f" — {rows[[r.get('label') for r in rows].index(gaps[0])]['skipped']}.")
    if name == "scaling" and doc.get("exponents"):
        e = doc["exponents"]
        f = lambda v: "–" if v is None else f"{v:.2f}"
        out.append(f"Fitted exponents (log–log slope): fit time ∝ pixels^{f(e.get('pixels_time'))}, "
                   f"∝ images^{f(e.get('images_time'))}; peak memory above the pre-fit RSS ∝ pixels^"
                   f"{f(e.get('pixels_memory'))}, ∝ images^{f(e.get('images_memory'))}.")
    if name == "stability":
        fails = [r for r in rows if r.get("failed")]
        out.append(f"{len(fails)} of {len(rows)} cells failed" + (": " + "; ".join(
            f"{r['sweep']}/{r['panel']} at {r['x_name']} = {r['x']}, {r['y_name']} = {r['y']} ({r['failed']})"
            for r in fails[:12]) + ("; …" if len(fails) > 12 else "") if fails else "") + ".")
    if name == "floor":
        fits = [r for r in rows if r.get("kind") == "fit" and r.get("equivalents")]
        if fits:
            out.append("Fit cost in forward+VJP equivalents: " + "; ".join(
                f"{r['label']} {r['size']}² {r['equivalents']:.0f} ({r['equivalents_per_step']:.1f} per step)" for r in fits) + ".")
    return out


def section(results: Path, readme_dir: Path) -> str:
    files = sorted(results.glob("*.json"))
    order = {k: i for i, k in enumerate(KNOWN)}
    files.sort(key=lambda p: (order.get(p.stem, len(order)), p.stem))
    lines = [START, "", "## Benchmarks", "",
             "Generated by `python benchmarks/report.py` from `benchmarks/results/*.json`; "
             "`benchmarks/README.md` says how to rerun each script (quick and full presets).", ""]
    for path in files:
        try:
            doc = load(path)
        except (json.JSONDecodeError, OSError) as e:
            lines += [f"### {path.stem}", "", f"(unreadable: {e})", ""]
            continue
        name = doc.get("benchmark") or path.stem
        title, what = KNOWN.get(path.stem, (path.stem.replace("_", " ").capitalize(), f"`{path.name}`."))
        lines += [f"### {title} (`{path.stem}`)", "", what, ""]
        # its chart, and any further charts NAME_*.png that have no result file of their own
        pngs = [path.with_suffix(".png")] + sorted(p for p in results.glob(f"{path.stem}_*.png")
                                                   if not p.with_suffix(".json").is_file())
        for png in (p for p in pngs if p.is_file()):
            rel = Path(*png.resolve().relative_to(readme_dir.resolve()).parts) if png.resolve().is_relative_to(readme_dir.resolve()) else png
            lines += [f"![{png.stem}]({rel.as_posix()})", ""]
        lines += [machine_line(doc), ""]
        kind = doc.get("benchmark") if doc.get("benchmark") in COLUMNS else path.stem
        for s in summary(kind, doc):
            lines += [s, ""]
        rows = [r for r in doc["rows"] if isinstance(r, dict)]
        if kind == "speed_accuracy":  # by size, the baseline first, then in the order the methods were run
            order = ["LS + integration", "lm point Lambert", "lm sphere Lambert", "lm point Blinn-Phong",
                     "lm sphere Blinn-Phong", "lm_generic", "gauss_newton", "dogleg", "jaxopt_lm", "scipy_trf"]

            def rank(label):
                base = str(label).replace(" c2f", "")
                return next((i for i, o in enumerate(order) if base == o or base.startswith(o + " ")), len(order))

            rows = sorted(rows, key=lambda r: (r.get("size") or 0, rank(r.get("label")), "c2f" in str(r.get("label"))))
        if rows:
            cols = COLUMNS.get(kind) or generic_columns(rows)
            big = len(rows) > 40
            if big:
                lines += ["<details><summary>" + f"all {len(rows)} rows" + "</summary>", ""]
            lines += [table(rows, cols), ""]
            if big:
                lines += ["</details>", ""]
        del name
    lines.append(END)
    return "\n".join(lines)


def rewrite(readme: Path, text: str) -> str:
    old = readme.read_text() if readme.is_file() else ""
    if START in old and END in old and old.index(START) < old.index(END):
        a, b = old.index(START), old.index(END) + len(END)
        return old[:a] + text + old[b:]
    marker = "\n## Known limitations"
    if marker in old:
        i = old.index(marker) + 1
        return old[:i] + text + "\n\n" + old[i:]
    return old.rstrip("\n") + "\n\n" + text + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--readme", type=Path, default=ROOT / "README.md")
    ap.add_argument("--results", type=Path, default=HERE / "results")
    ap.add_argument("--check", action="store_true", help="print the section, write nothing")
    args = ap.parse_args(argv)
    text = section(args.results, args.readme.parent)
    if args.check:
        print(text)
        return 0
    args.readme.write_text(rewrite(args.readme, text))
    print(f"rewrote the benchmark section of {args.readme} from {len(list(args.results.glob('*.json')))} result files")
    return 0


if __name__ == "__main__":
    sys.exit(main())
