"""Issue 3 acceptance: cast shadows the model lacks.  With ≥ 30 % of the object's pixels in a
cast shadow in at least one image (from the generator) and 1 % noise, the Geman–McClure fit
stays within 2× the error of the same scene rendered without shadows; the L2 fit is reported.

    python benchmarks/cast_shadows.py                       # 64², light polar angles 30–60°
    python benchmarks/cast_shadows.py --size 128 --polars 40 50

Scene: the Gaussian heightfield (blob albedo, 8 near point lights on a ring 5 units away at the
given polar angle: steeper light, longer shadows), 1 % Gaussian noise, seed 0; every fit starts
from least squares + integration with the default stages (L2, then Geman–McClure).  Rows:
polar angle, the shadowed fractions (pixels shadowed in ≥ 1 image; observations), mean angular
error against the true depth map's normals for L2 and Geman–McClure with and without shadows,
the ratio GM(shadows) / GM(no shadows), and ``accepted`` where ≥ 30 % of pixels are shadowed.

Writes ``benchmarks/results/cast_shadows.json``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402

DATA = {
    "scene": "heightfield",
    "num_lights": 8,
    "albedo": "blobs",
    "light_type": "point",
    "light_distance": 5.0,
    "noise": 0.01,
    "seed": 0,
}
LOSSES = {"l2": {"data": "l2"}, "gm": {"data": "geman_mcclure"}}
#: the acceptance: Geman–McClure within this factor of the shadow-free error …
ACCEPT_RATIO = 2.0
#: … once at least this fraction of the pixels is in a cast shadow in some image
MIN_SHADOWED = 0.3


def fractions(scene) -> tuple[float, float]:
    """(pixels of the mask shadowed in at least one image, shadowed observations)."""
    import numpy as np

    vis = np.asarray(scene.truth.visibility)[:, np.asarray(scene.mask, bool)]
    return float((vis.min(0) < 1).mean()), float(1.0 - vis.mean())


def one(size: int, polar: float) -> dict:
    from sfs_jax.fitting import fit_scene

    row = {"size": size, "light_polar_deg": polar}
    for shadows in (True, False):
        for name, loss in LOSSES.items():
            data = {**DATA, "size": size, "light_polar_deg": polar, "shadows": shadows}
            scene, cfg, raw = common.scene_and_config(data, {"light": "point"}, {"solver": "lm"}, loss)
            if shadows and name == "l2":
                row["shadowed_pixels"], row["shadowed_observations"] = fractions(scene)
                row["config"] = raw
            t0 = time.perf_counter()
            res = fit_scene(scene, cfg, log=None)
            key = f"{name}{'' if shadows else '_no_shadows'}"
            row[f"{key}_deg"] = res.metrics["model_mean_angular_error_deg"]
            row[f"{key}_depth_rel_rmse"] = res.metrics.get("depth_rel_rmse")
            row[f"{key}_wall_s"] = time.perf_counter() - t0
            row[f"{key}_stages"] = [f"{s.name}:{s.steps}:{s.result}" for s in res.stages]
    row["gm_ratio"] = row["gm_deg"] / max(row["gm_no_shadows_deg"], 1e-12)
    if row["shadowed_pixels"] >= MIN_SHADOWED:
        row["accepted"] = bool(row["gm_ratio"] <= ACCEPT_RATIO)
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--polars", type=float, nargs="*", default=[30.0, 40.0, 50.0, 60.0])
    ap.add_argument("--out", type=Path, default=common.RESULTS / "cast_shadows.json")
    args = ap.parse_args(argv)
    common.setup_jax()
    res = common.Results(
        "cast_shadows", "default", args.out, data=DATA, accept_ratio=ACCEPT_RATIO, min_shadowed=MIN_SHADOWED
    )
    for polar in args.polars:
        try:
            row = one(args.size, polar)
        except Exception as e:  # noqa: BLE001 - a sweep records failures as rows
            row = {"size": args.size, "light_polar_deg": polar, "failed": f"exception: {type(e).__name__}: {e}"[:300]}
        res.add(row)
        f = common.fmt
        print(
            f"{args.size}² polar {polar:g}°: shadowed pixels {f(row.get('shadowed_pixels'), '.0%')} "
            f"(observations {f(row.get('shadowed_observations'), '.1%')})  L2 {f(row.get('l2_deg'), '.3f')}°  "
            f"GM {f(row.get('gm_deg'), '.3f')}°  without shadows: L2 {f(row.get('l2_no_shadows_deg'), '.3f')}° "
            f"GM {f(row.get('gm_no_shadows_deg'), '.3f')}°  GM ratio {f(row.get('gm_ratio'), '.2f')}  "
            f"{'' if 'accepted' not in row else ('accepted' if row['accepted'] else 'NOT accepted')} "
            f"{row.get('failed') or ''}",
            flush=True,
        )
    res.save()
    print(f"wrote {args.out} in {res.doc['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
