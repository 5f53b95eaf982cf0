"""Issue 3 acceptance: Blinn–Phong highlights (s = 0.5, α = 30) fitted to ≤ 0.2°, and the
Lambert-only fits of the same data with L2 and with Geman–McClure.

    python benchmarks/blinn_phong.py                 # 64²
    python benchmarks/blinn_phong.py --sizes 64 128

Scene: the synthetic sphere of ``speed_accuracy.py`` (blob albedo, 8 point lights on a ring 5
units from the object, noise-free) rendered with Blinn–Phong highlights s = 0.5, α = 30; every
fit starts from least squares + integration (for the Blinn–Phong model: highlight-rejecting,
specular-compensated least squares with (s, α) estimated by variable projection; see
``sfs_jax.fitting.start.initial_params``), default stages, the config's defaults otherwise.
Rows: ``model`` (blinn_phong / lambert), ``loss`` (l2 / geman_mcclure), mean angular error
against the true normals and against the true depth map's own normals (``model_…``, what a
perfect fit reaches), depth relative RMSE, the fitted and the starting s and α, fit time (the
median of ``--repeats`` post-compile runs), compile time of the first run, LS start time.

Writes ``benchmarks/results/blinn_phong.json``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402

DATA = {
    "scene": "sphere",
    "num_lights": 8,
    "albedo": "blobs",
    "light_type": "point",
    "light_distance": 5.0,
    "reflectance": "blinn_phong",
    "specular": 0.5,
    "shininess": 30.0,
    "noise": 0.0,
    "seed": 0,
}
#: (label, model, loss)
VARIANTS = [
    ("Blinn-Phong L2", {"reflectance": "blinn_phong"}, {"data": "l2"}),
    ("Lambert L2", {"reflectance": "lambert"}, {"data": "l2"}),
    ("Lambert Geman-McClure", {"reflectance": "lambert"}, {"data": "geman_mcclure"}),
]
ACCEPT_DEG = 0.2


def one(size: int, label: str, model: dict, loss: dict, repeats: int) -> dict:
    import numpy as np

    from sfs_jax.fitting import fit_scene

    scene, cfg, raw = common.scene_and_config({**DATA, "size": size}, model, {"solver": "lm"}, loss)
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = fit_scene(scene, cfg, log=None)
        runs.append((time.perf_counter() - t0, res))
    res = runs[-1][1]
    mat = res.params.material
    row = {
        "label": label,
        "size": size,
        "mask_pixels": int(np.asarray(scene.mask).sum()),
        "config": raw,
        **{k: res.metrics.get(k) for k in common.METRIC_KEYS},
        "fit_s": common.median([r.timing["fit_s"] for _, r in runs]),
        "init_s": common.median([r.timing["init_s"] for _, r in runs]),
        "compile_s": runs[0][1].timing["compile_s"],
        "first_wall_s": runs[0][0],
        "fit_runs_s": [r.timing["fit_s"] for _, r in runs],
        "repeats": repeats,
        "steps": sum(s.steps for s in res.stages),
        "stages": [f"{s.name}:{s.solver}:{s.steps}:{s.result}" for s in res.stages],
    }
    if mat.lobe != "none":
        row.update(
            specular=float(np.mean(np.asarray(mat.specular))),
            shininess=float(mat.shininess),
            specular_start=res.init.get("specular_init"),
            shininess_start=res.init.get("shininess_init"),
            accepted=bool(row["model_mean_angular_error_deg"] <= ACCEPT_DEG),
        )
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="*", default=[64])
    ap.add_argument("--repeats", type=int, default=1, help="post-compile fits per row (median)")
    ap.add_argument("--only", nargs="*", help="labels to run")
    ap.add_argument("--out", type=Path, default=common.RESULTS / "blinn_phong.json")
    args = ap.parse_args(argv)
    common.setup_jax()
    res = common.Results(
        "blinn_phong",
        "custom" if args.only else "default",
        args.out,
        sizes=args.sizes,
        data=DATA,
        accept_deg=ACCEPT_DEG,
    )
    for size in args.sizes:
        for label, model, loss in VARIANTS:
            if args.only and label not in args.only:
                continue
            try:
                row = one(size, label, model, loss, args.repeats)
            except Exception as e:  # noqa: BLE001 - a sweep records failures as rows
                row = {"label": label, "size": size, "failed": f"exception: {type(e).__name__}: {e}"[:300]}
            res.add(row)
            print(
                f"{label} {size}²: err {common.fmt(row.get('mean_angular_error_deg'), '.3f')}°  "
                f"model err {common.fmt(row.get('model_mean_angular_error_deg'), '.3f')}°  "
                f"depth rel {common.fmt(row.get('depth_rel_rmse'), '.2e')}  "
                f"s {common.fmt(row.get('specular'), '.4f')} α {common.fmt(row.get('shininess'), '.3f')}  "
                f"fit {common.fmt(row.get('fit_s'))} s  compile {common.fmt(row.get('compile_s'))} s  "
                f"init {common.fmt(row.get('init_s'))} s  steps {row.get('steps')}  {row.get('failed') or ''}",
                flush=True,
            )
    res.save()
    print(f"wrote {args.out} in {res.doc['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
