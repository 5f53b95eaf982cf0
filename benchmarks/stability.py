"""Stability maps: where each method fails.  Heatmaps of the mean angular error over pairs of
scene and fit settings, failures (NaN, exception, divergence, error > 5°) marked.

    python benchmarks/stability.py --quick     # 1–3 values per axis, the cheap panels (~4 min warm cache)
    python benchmarks/stability.py             # finer grids, every panel (282 cells, ~10 min cold)
    python benchmarks/stability.py --sweeps noise_lights init

Sweeps (each a figure row; panels are the models or losses compared):

* ``light_size``: sphere-light data, light radius/distance × light distance; point model
  against the sphere model (true radius known).
* ``noise_lights``: Gaussian noise (fraction of the image maximum) × number of lights.
* ``specular``: Blinn–Phong data, specular strength × shininess; Lambert against Blinn–Phong
  model, L2 against Geman–McClure (full preset: all four; quick: the L2 pair).
* ``shadows``: the Gaussian heightfield with cast shadows, light elevation (polar angle, which
  sets the shadowed fraction, recorded per row) × loss.
* ``init``: the start's depth scaled and offset (LS + integration start transformed); and a
  plane start at several depths.
* ``light_calibration``: the lights the fit is told about displaced by σ × light distance in
  random directions; with and without refining the light positions (full preset).
* ``albedo``: albedo texture contrast × albedo smoothness weight λ (``loss.lambda_albedo``),
  with 1 % noise.

Everything at 64², 8 lights unless the sweep varies it, L2 unless the panel says otherwise, one
fit per cell (these are error maps; fit times are recorded but not medians).  Writes
``benchmarks/results/stability.json`` and ``stability.png``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402

SIZE = 64
BASE = {
    "scene": "sphere",
    "size": SIZE,
    "num_lights": 8,
    "albedo": "blobs",
    "light_type": "point",
    "light_distance": 5.0,
    "noise": 0.0,
    "seed": 0,
}
L2 = {"data": "l2"}
GM = {"data": "geman_mcclure"}


@dataclasses.dataclass
class Cell:
    sweep: str
    panel: str
    x_name: str
    x: float
    y_name: str
    y: object
    data: dict
    model: dict
    fit: dict
    loss: dict
    transform: object = None
    scene_hook: object = None
    extra: dict = dataclasses.field(default_factory=dict)


def grid(quick, q, f):
    return q if quick else f


# --------------------------------------------------------------------------- sweeps


def light_size(quick):
    ratios = grid(quick, [0.05, 0.25], [0.02, 0.05, 0.1, 0.2, 0.3])
    dists = grid(quick, [3.0, 8.0], [2.5, 3.0, 4.0, 6.0, 10.0])
    for panel, model in (("point model", {"light": "point"}), ("sphere model (true R)", {"light": "data"})):
        for d in dists:
            for q in ratios:
                yield Cell(
                    "light_size",
                    panel,
                    "light radius / distance",
                    q,
                    "light distance",
                    d,
                    {**BASE, "light_type": "sphere", "light_radius": q * d, "light_distance": d},
                    model,
                    {},
                    L2,
                )


def noise_lights(quick):
    noises = grid(quick, [0.005, 0.03], [0.0, 0.005, 0.01, 0.02, 0.05])
    ks = grid(quick, [4, 16], [4, 8, 16, 32, 64])
    for k in ks:
        for s in noises:
            yield Cell(
                "noise_lights",
                "Lambert, L2",
                "noise σ (fraction of max)",
                s,
                "number of lights",
                k,
                {**BASE, "num_lights": k, "noise": s},
                {},
                {},
                L2,
            )


def specular(quick):
    specs = grid(quick, [0.2, 1.0], [0.1, 0.3, 0.6, 1.0, 2.0])
    shins = grid(quick, [30.0], [5.0, 15.0, 30.0, 60.0, 120.0])
    panels = [("Lambert model, L2", "lambert", L2), ("Blinn-Phong model, L2", "blinn_phong", L2)]
    if not quick:
        panels += [
            ("Lambert model, Geman-McClure", "lambert", GM),
            ("Blinn-Phong model, Geman-McClure", "blinn_phong", GM),
        ]
    for panel, refl, loss in panels:
        for a in shins:
            for s in specs:
                yield Cell(
                    "specular",
                    panel,
                    "specular strength",
                    s,
                    "shininess",
                    a,
                    {**BASE, "reflectance": "blinn_phong", "specular": s, "shininess": a},
                    {"reflectance": refl},
                    {},
                    loss,
                )


def shadows(quick):
    polars = grid(quick, [20.0, 40.0, 60.0], [10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0])
    for panel, loss in (("heightfield, cast shadows", L2), ("heightfield, cast shadows", GM)):
        for p in polars:
            yield Cell(
                "shadows",
                panel,
                "light polar angle (°)",
                p,
                "loss",
                loss["data"],
                {**BASE, "scene": "heightfield", "shadows": True, "light_polar_deg": p},
                {},
                {},
                loss,
            )


def _scale_offset(scale, offset):
    def fn(params, scene):
        import equinox as eqx
        import jax.numpy as jnp

        m = jnp.asarray(scene.mask)
        z = params.depth
        zc = jnp.sum(jnp.where(m, z, 0.0)) / jnp.maximum(jnp.sum(m), 1)
        z2 = jnp.where(m, scale * z + offset * zc, z * scale + offset * zc)
        return eqx.tree_at(lambda p: p.depth, params, z2)

    return fn


def init(quick):
    offsets = grid(quick, [-0.2, 0.3], [-0.4, -0.2, -0.1, 0.0, 0.1, 0.2, 0.4])
    scales = grid(quick, [0.9, 1.5], [0.8, 0.9, 1.0, 1.2, 1.5, 2.0])
    for s in scales:
        for o in offsets:
            yield Cell(
                "init",
                "LS start, depth × scale + offset × mean depth",
                "depth offset (× mean depth)",
                o,
                "depth scale",
                s,
                dict(BASE),
                {},
                {},
                L2,
                transform=_scale_offset(s, o),
            )
    for z0 in grid(quick, [4.0], [3.0, 4.0, 4.5, 5.0, 5.5, 6.0, 8.0]):
        yield Cell(
            "init",
            "plane start",
            "plane depth",
            z0,
            "start",
            "plane",
            dict(BASE),
            {},
            {"init": "plane", "init_depth": z0},
            L2,
        )
    # a working distance the user measured roughly (the object's centre is 5 away): the fit's
    # distance trials around it (fit.start_distance) must find the basin from ×0.5 to ×2
    for f in grid(quick, [0.5, 2.0], [0.5, 0.7, 0.85, 1.0, 1.2, 1.5, 2.0]):
        yield Cell(
            "init",
            "LS start, data.working_distance × factor",
            "working distance (× true)",
            f,
            "start",
            "given distance",
            {**BASE, "working_distance": 5.0 * f},
            {},
            {},
            L2,
        )


def _displace_lights(sigma, seed=1):
    def hook(scene):
        import equinox as eqx
        import jax.numpy as jnp

        pos = np.asarray(scene.lights.position, np.float64)
        rng = np.random.default_rng(seed)
        d = rng.normal(size=pos.shape)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        dist = np.linalg.norm(pos - np.array([0.0, 0.0, 5.0]), axis=1, keepdims=True)
        new = pos + sigma * dist * d
        lights = eqx.tree_at(lambda l: l.position, scene.lights, jnp.asarray(new, scene.lights.position.dtype))
        return dataclasses.replace(scene, lights=lights)

    return hook


def light_calibration(quick):
    sigmas = grid(quick, [0.01, 0.05, 0.15], [0.0, 0.01, 0.02, 0.05, 0.1, 0.15, 0.25])
    panels = [("lights as given", {}, L2)]
    if not quick:
        panels.append(
            (
                "light positions refined",
                {
                    "stages": [
                        {"name": "warm", "free": ["depth", "albedo"], "loss": "l2"},
                        {"name": "lights", "free": ["depth", "albedo", "light_position"], "loss": "l2"},
                    ]
                },
                L2,
            )
        )
    for panel, fit, loss in panels:
        for s in sigmas:
            yield Cell(
                "light_calibration",
                panel,
                "light position error σ (× light distance)",
                s,
                "lights",
                panel,
                dict(BASE),
                {},
                fit,
                loss,
                scene_hook=_displace_lights(s),
            )


def _albedo_contrast(contrast, noise=0.01, seed=2):
    """Lambert images are linear in albedo: rescale the noise-free images to an albedo of the
    given contrast (max−min)/(max+min) about the same mean, then add the noise."""

    def hook(scene):
        from sfs_jax.synthetic import add_noise

        m = np.asarray(scene.mask, bool)
        a = np.asarray(scene.truth.albedo, np.float64)
        mean = a[m].mean()
        dev = (a - mean) / max(np.abs(a[m] - mean).max(), 1e-12)
        new = np.where(m, mean * (1.0 + contrast * dev), a)
        ratio = np.where(m, new / np.maximum(a, 1e-12), 0.0)
        images = np.asarray(scene.images, np.float64) * ratio[None]
        images = add_noise(images, noise, "gaussian", np.random.default_rng(seed)).astype(scene.images.dtype)
        truth = dataclasses.replace(scene.truth, albedo=new.astype(np.asarray(scene.truth.albedo).dtype))
        return dataclasses.replace(scene, images=images, truth=truth)

    return hook


def albedo(quick):
    contrasts = grid(quick, [0.2, 0.9], [0.1, 0.3, 0.5, 0.7, 0.9])
    lams = grid(quick, [0.0, 0.1], [0.0, 0.01, 0.03, 0.1, 0.3, 1.0])
    for lam in lams:
        for c in contrasts:
            yield Cell(
                "albedo",
                "albedo contrast × λ (1 % noise)",
                "albedo contrast (max−min)/(max+min)",
                c,
                "λ albedo",
                lam,
                dict(BASE),
                {},
                {},
                {**L2, "lambda_albedo": lam},
                scene_hook=_albedo_contrast(c),
            )


SWEEPS = {
    "light_size": light_size,
    "noise_lights": noise_lights,
    "specular": specular,
    "shadows": shadows,
    "init": init,
    "light_calibration": light_calibration,
    "albedo": albedo,
}


def _shadow_fraction(data):
    from sfs_jax.synthetic import make_scene

    sc = make_scene(**{k: v for k, v in data.items()})
    if sc.truth is None or sc.truth.visibility is None:
        return None
    v = np.asarray(sc.truth.visibility)[:, np.asarray(sc.mask, bool)]
    return float(1.0 - v.mean())


# --------------------------------------------------------------------------- chart


def plot(rows, path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    sweeps = [s for s in SWEEPS if any(r["sweep"] == s for r in rows)]
    panels = {s: list(dict.fromkeys(r["panel"] for r in rows if r["sweep"] == s)) for s in sweeps}
    ncol = max(len(p) for p in panels.values())
    fig, axes = plt.subplots(
        len(sweeps), ncol, figsize=(5.2 * ncol + 1.2, 3.3 * len(sweeps)), squeeze=False, layout="constrained"
    )
    norm = LogNorm(vmin=0.01, vmax=30.0)
    cmap = plt.get_cmap("magma_r").copy()
    for i, s in enumerate(sweeps):
        for j in range(ncol):
            ax = axes[i, j]
            if j >= len(panels[s]):
                ax.axis("off")
                continue
            pr = [r for r in rows if r["sweep"] == s and r["panel"] == panels[s][j]]
            xs = sorted({r["x"] for r in pr})
            ys = list(dict.fromkeys(r["y"] for r in pr))
            try:
                ys = sorted(ys)
            except TypeError:
                pass
            grid_ = np.full((len(ys), len(xs)), np.nan)
            for r in pr:
                e = r.get("mean_angular_error_deg")
                grid_[ys.index(r["y"]), xs.index(r["x"])] = np.nan if e is None else max(e, 0.01)
            ax.imshow(grid_, norm=norm, cmap=cmap, origin="lower", aspect="auto")
            for r in pr:
                yi, xi = ys.index(r["y"]), xs.index(r["x"])
                e = r.get("mean_angular_error_deg")
                txt = "–" if e is None else f"{e:.2g}°"
                if r.get("failed"):
                    reason = r["failed"].split(":")[0].replace("error>5deg", ">5°")
                    ax.add_patch(
                        plt.Rectangle((xi - 0.5, yi - 0.5), 1, 1, fill=False, hatch="xx", edgecolor="tab:cyan", lw=0)
                    )
                    txt += f"\n{reason}"
                if r.get("shadow_fraction") is not None:
                    txt += f"\n{100 * r['shadow_fraction']:.0f}% shadow"
                ax.text(xi, yi, txt, ha="center", va="center", fontsize=9, color="white" if (e or 0) > 1 else "black")
            ax.set_xticks(range(len(xs)))
            ax.set_xticklabels([f"{x:g}" for x in xs], fontsize=7)
            ax.set_yticks(range(len(ys)))
            ax.set_yticklabels([f"{y:g}" if isinstance(y, (int, float)) else str(y) for y in ys], fontsize=7)
            ax.set_xlabel(pr[0]["x_name"], fontsize=8)
            ax.set_ylabel(pr[0]["y_name"], fontsize=8)
            ax.set_title(f"{s}: {panels[s][j]}", fontsize=9)
    sm = plt.cm.ScalarMappable(norm=norm, cmap=cmap)
    fig.colorbar(sm, ax=axes, shrink=0.3, aspect=30, label="mean angular error (°, log); hatched = failed")
    fig.suptitle(
        f"stability: mean angular error against the true normals, {SIZE}², 8 lights unless varied; "
        "failures (NaN, divergence, > 5°) hatched",
        fontsize=10,
    )
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--sweeps", nargs="*", choices=list(SWEEPS))
    ap.add_argument("--out", type=Path, default=common.RESULTS / "stability.json")
    ap.add_argument("--plot-only", action="store_true", help="redraw the chart from the JSON")
    args = ap.parse_args(argv)
    if args.plot_only:
        return plot(common.read_json(args.out)["rows"], args.out.with_suffix(".png"))
    common.setup_jax()
    names = args.sweeps or list(SWEEPS)
    res = common.Results(
        "stability",
        "quick" if args.quick else "full",
        args.out,
        size=SIZE,
        fail_threshold_deg=common.FAIL_DEG,
        base_data=BASE,
        sweeps=names,
    )
    for name in names:
        for c in SWEEPS[name](args.quick):
            tags = {
                "sweep": c.sweep,
                "panel": c.panel,
                "x_name": c.x_name,
                "x": c.x,
                "y_name": c.y_name,
                "y": c.y,
                "label": f"{c.sweep}/{c.panel}",
                **c.extra,
            }
            row = common.synthetic_fit(
                c.data, c.model, c.fit, c.loss, repeats=1, transform=c.transform, scene_hook=c.scene_hook, **tags
            )
            if c.data.get("shadows"):
                row["shadow_fraction"] = _shadow_fraction(c.data)
            res.add(row)
            common.print_row(row, keys=("sweep", "panel", "x", "y"))
    plot(res.rows, args.out.with_suffix(".png"))
    print(f"wrote {args.out} and {args.out.with_suffix('.png')} in {res.doc['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
