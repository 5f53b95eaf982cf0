"""What the rig analysis says and writes: the verdict, the printed table, the entries of
``effective_lights.json``, the deviation chart and the output folder (``rig_report.json``,
``deviation.png``, ``effective_lights.json``)."""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np

from ...model.lights.effective import area_radius, naive_point_light
from ...outputs import atomic_output_dir, write_json
from .photometry import horizon_omegas, light_kind, line_deviation_map, unit

__all__ = [
    "verdict",
    "format_table",
    "effective_light_entry",
    "plot_deviation",
    "write_rig_outputs",
]


def verdict(report: dict) -> str:
    """One sentence: is the point approximation accurate enough for this rig, and if not, what
    to use instead."""
    tol = report["tolerance_deg"]
    dev = 100.0 * report["worst_deviation_of_facing"]
    err = report["fit"]["point"]["mean_deg"]
    if err < tol:
        return (
            f"A point light is accurate enough here: worst irradiance deviation {dev:.2g}% of the facing "
            f"irradiance, point-model fit error {err:.2f}° (< {tol:g}°)."
        )
    kinds = sorted({r["type"] for r in report["lights"] if r["type"] != "point"})
    fits = report["fit"]
    eff = fits.get("effective_point", {}).get("mean_deg")
    area = fits.get("area", {}).get("mean_deg")
    alt = []
    if eff is not None and eff < tol:
        alt.append(f"the effective point lights of effective_lights.json (fit error {eff:.2f}°)")
    if area is not None:
        alt.append(f"model.light: {'/'.join(kinds)} (area-model fit error {area:.2f}°)")
    elif not alt:
        alt.append(
            f"model.light: {'/'.join(kinds)}"
            if len(kinds) == 1
            else f"area-light models ({'/'.join(kinds)}; the fitter takes one light class, so fit them apart)"
        )
    return (
        f"A point light is not accurate enough here: point-model fit error {err:.2f}° (≥ {tol:g}°), worst "
        f"irradiance deviation {dev:.2g}% of the facing irradiance; use " + " or ".join(alt) + " instead."
    )


def format_table(report: dict) -> str:
    """The short table ``sfs-jax rig`` prints: one row per light, then the fit errors."""
    rows = ["light  type    R/d     worst dev   rel dev ω≤60°  effective-point mismatch (rms, naive → effective)"]
    for r in report["lights"]:
        rows.append(
            f"{r['index']:5d}  {r['type']:<6}  {r['r_over_d']:.4f}  {100 * r['worst_of_facing']:8.3f}%  "
            f"{100 * r['worst_relative_60deg']:10.3f}%    {100 * r['naive_rms']:.3f}% → {100 * r['effective_rms']:.3f}%"
        )
    for name, f in report["fit"].items():
        if "mean_deg" in f:
            rows.append(
                f"{name + '-model fit':<24} mean normal error {f['mean_deg']:.3f}° (median {f['median_deg']:.3f}°, "
                f"{f['steps']} LM steps, fit {f['fit_s']:.2f} s, compile {f['compile_s']:.1f} s)"
            )
        else:
            rows.append(f"{name + '-model fit':<24} skipped: {f['skipped']}")
    return "\n".join(rows)


def effective_light_entry(area, eff, info: dict) -> dict:
    """One light of ``effective_lights.json``: the light-file keys of :mod:`sfs_jax.io.folder`
    (position, intensity, attenuation, axis, falloff) of the effective point light ``eff``
    (:func:`~sfs_jax.model.lights.effective.effective_point_light`) plus the area light it stands for
    and the remaining mismatch ``info``."""
    return {
        "position": np.asarray(eff.position).tolist(),
        "intensity": float(eff.intensity),
        "attenuation": np.asarray(eff.attenuation).tolist(),
        "axis": np.asarray(eff.falloff.axis).tolist(),
        "falloff": float(eff.falloff.exponent),
        "area_light": {
            "type": light_kind(area),
            "position": np.asarray(area.position).tolist(),
            "radius": area_radius(area),
            "intensity": float(area.intensity),
        },
        "offset": (np.asarray(eff.position) - np.asarray(area.position)).tolist(),
        "mismatch": info,
    }


# --------------------------------------------------------------------------- chart and files


def plot_deviation(path, panels: list, title: str = "", ncols: int = 2):
    """Deviation chart: δ (%) over ω (degrees) × R/d, one panel per entry of ``panels``
    [(title, ω_deg (W,), r_over_d (Pn,), δ (Pn, W))] in rows of ``ncols``; symmetric-log colours
    (±100 % clipped, linear within ±0.01 %), the point light's horizon ω = 90° dashed, ±1 %
    contours, log R/d where it spans a decade."""
    # lazy: matplotlib adds 0.7-1.2 s to the rig analysis' 3-5 s import; only the chart needs it
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import SymLogNorm
    from matplotlib.figure import Figure

    nrows = -(-len(panels) // ncols)
    ncols = min(ncols, len(panels))
    fig = Figure(figsize=(4.6 * ncols + 1.2, 3.6 * nrows + (0.6 if title else 0.0)), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False)).ravel()
    norm = SymLogNorm(linthresh=0.01, vmin=-100.0, vmax=100.0, base=10)
    im = None
    for ax, (label, om, rd, dev) in zip(axes, panels):
        order = np.argsort(rd)
        v = np.clip(100.0 * dev[order], -100.0, 100.0)
        im = ax.pcolormesh(om, rd[order], v, cmap="RdBu_r", norm=norm, shading="nearest")
        if np.nanmin(v) < -1.0 < np.nanmax(v) or np.nanmin(v) < 1.0 < np.nanmax(v):
            cs = ax.contour(om, rd[order], v, levels=[-1.0, 1.0], colors="k", linewidths=0.7)
            ax.clabel(cs, fmt="%g%%", fontsize=7)
        if om.min() <= 90.0 <= om.max():
            ax.axvline(90.0, color="k", ls="--", lw=0.8)
        ax.set_xlabel("angle ω between normal and light direction (deg)", fontsize=8)
        ax.set_ylabel("R/d (light radius / distance)", fontsize=8)
        if rd.max() / max(rd.min(), 1e-12) > 5:
            ax.set_yscale("log")
        ax.tick_params(labelsize=7)
        ax.set_title(label, fontsize=8)
    for ax in axes[len(panels) :]:
        ax.set_visible(False)
    cb = fig.colorbar(im, ax=list(axes[: len(panels)]), shrink=0.9)
    cb.set_label("δ = (E_area − E_point)/E_point (%)\nbeyond ω = 90°: (E_area − E_point)/E_facing", fontsize=8)
    if title:
        fig.suptitle("\n".join(textwrap.wrap(title, 110)), fontsize=8)
    fig.savefig(path, format="png")


def _plot_message(path, text: str):
    """A chart that only says ``text``."""
    # lazy: matplotlib adds 0.7-1.2 s to the rig analysis' 3-5 s import; only the chart needs it
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5, 2), dpi=100)
    FigureCanvasAgg(fig)
    fig.text(0.5, 0.5, text, ha="center", va="center")
    fig.savefig(path, format="png")


def _distinct_panels(lights: list, centre, radius: float) -> list:
    """Two chart panels (all normals; the horizon band zoomed) per distinct (class, R/ρ,
    distance/ρ, emitter tilt) light — a ring's lights are alike, so it gets one pair; at most
    three lights."""
    seen, panels = [], []
    for i, area in enumerate(lights):
        if area_radius(area) == 0:
            continue
        p = np.asarray(area.position, np.float64)
        dist = float(np.linalg.norm(p - centre))
        tilt = float(np.dot(unit(centre - p), unit(np.asarray(getattr(area, "axis", centre - p), np.float64))))
        key = (light_kind(area), round(area_radius(area) / radius, 4), round(dist / radius, 4), round(tilt, 4))
        if key in seen:
            continue
        seen.append(key)
        naive = naive_point_light(area)
        name = f"light {i} ({light_kind(area)}, R = {area_radius(area):g}, d = {dist:.4g})"
        om, rd, dev = line_deviation_map(area, naive, centre, radius)
        panels.append((f"{name}: positions across the object", om, rd, dev))
        sig = float(np.arcsin(min(area_radius(area) / (dist - radius), 1.0)))
        om, rd, dev = line_deviation_map(area, naive, centre, radius, omegas=horizon_omegas(sig))
        panels.append((f"{name}: the horizon band, zoomed", om, rd, dev))
        if len(panels) == 6:
            break
    return panels


def write_rig_outputs(report: dict, out_dir, overwrite: bool = False) -> Path:
    """``rig_report.json``, ``deviation.png`` and ``effective_lights.json`` into ``out_dir``,
    atomically (:func:`sfs_jax.outputs.atomic_output_dir`)."""
    rig = report["rig"]
    centre = np.array([0.0, 0.0, rig["object"]["distance"]])
    clean = {k: v for k, v in report.items() if not k.startswith("_")}
    with atomic_output_dir(out_dir, overwrite) as d:
        write_json(d / "rig_report.json", clean)
        write_json(
            d / "effective_lights.json",
            {
                "frame": "opencv camera frame: x right, y down, z forward; lengths in scene units",
                "note": "point lights that best mimic each area light over the object's working volume; the 'lights' "
                "entries use the light-file keys of sfs_jax.io.folder (att = a + b r + c r^2, falloff exponent "
                "of max(-l.S, 0)^e about axis S)",
                "lights": report["_effective"],
            },
        )
        panels = _distinct_panels(report["_lights"], centre, rig["object"]["radius"])
        if not panels:  # a rig of point lights: nothing deviates; say so on the chart
            _plot_message(d / "deviation.png", "all lights are point lights: no deviation")
        else:
            plot_deviation(d / "deviation.png", panels, report["verdict"])
    return Path(out_dir)
