"""The fitter's accuracy on noise-free data, in float32 and in float64, side by side in one run.

    python benchmarks/accuracy.py                  # 128²: sphere and heightfield, noise-free and
                                                   # 16-bit quantisation noise (about a minute)
    python benchmarks/accuracy.py --sizes 64 128 256

Scenes: the synthetic sphere and heightfield with a blob albedo, 8 near point lights on a ring,
Lambert, noise-free and with the noise of 16-bit quantisation (σ = 1/(65535·√12)), images
rendered in float64 and stored in float32; the product's path (``fit_scene`` with the default stages and tolerances,
started from least squares + integration), depth and albedo free, L2 data term; ``fit.dtype``
float32 (the default) and float64.  Targets (issue 3): mean angular error ≤ 0.05° against the
true depth map's own normals and depth relative RMSE ≤ 1e-4.

Each float64 row also carries the *float32 evaluation floor*: the energy at the float64 optimum
with its depth map rounded to float32 and evaluated in float32, against the same energy in
float64.  Rounding every depth to float32 (or log z, as the fit once held it) roughens the
normals, which are differences of nearby depths: that floor (4e-7 and 2e-7 at 128², against
optima of 3e-8 and 1.5e-9) lay above the cost change along the weakly observed depth-scale
direction, and float32 fits stopped at depth errors of 2.4e-4 and 3.9e-4.  The fit now holds
the depth as u = log(z/z₀) from its start z₀, with z₀'s differences taken in float64
(``sfs_jax.energy.depth_reference``), and float32 fits end at float64's cost.

Writes ``benchmarks/results/accuracy.json`` (rows: scene, size, dtype, steps, fit and compile
time, both angular errors, depth relative RMSE, final cost, whether the targets are met).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402

TARGET_DEG, TARGET_DEPTH = 0.05, 1e-4
#: the noise of 16-bit quantisation: a uniform error of one level in 65535
NOISE_16BIT = 1.0 / (65535 * 12**0.5)
DATA = {"num_lights": 8, "albedo": "blobs", "light_type": "point", "reflectance": "lambert", "noise": 0.0, "seed": 0}


def make(data: dict):
    """The scene and config of ``data``, the images rendered in float64 (and stored in float32,
    as every synthetic scene): both dtypes fit the same correctly rounded images."""
    import jax

    with jax.enable_x64(True):
        return common.scene_and_config(data, None, None, {"data": "l2"})[:2]


def evaluation_floor(scene, cfg, params) -> dict:
    """The energy at ``params`` (a float64 optimum), its depth rounded to float32 and evaluated in
    float32, and in float64."""
    import jax.numpy as jnp

    from sfs_jax.energy import energy
    from sfs_jax.fitting.problem import as_dtype, build_problem
    from sfs_jax.fitting.pyramid import crop_params, crop_to_mask

    cropped, box = crop_to_mask(scene)
    out = {}
    for name, dtype in (("float32", jnp.float32), ("float64", jnp.float64)):
        c = cfg.model_copy(update={"fit": cfg.fit.model_copy(update={"dtype": name})})
        problem = build_problem(cropped, c, as_dtype(crop_params(params, box), dtype), ("depth", "albedo"))
        free = {n: problem.init_raw[n] for n in ("depth", "albedo")}
        out[f"energy_at_float64_optimum_{name}"] = float(energy(free, problem))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="*", default=[128])
    ap.add_argument("--scenes", nargs="*", default=["sphere", "heightfield"])
    ap.add_argument(
        "--noise",
        type=float,
        nargs="*",
        default=[0.0, NOISE_16BIT],
        help="image noise σ (default: none, and 16-bit quantisation's 1/(65535·√12))",
    )
    ap.add_argument("--repeats", type=int, default=3, help="post-compile fits per row (median)")
    ap.add_argument("--out", type=Path, default=common.RESULTS / "accuracy.json")
    args = ap.parse_args(argv)
    common.setup_jax()
    res = common.Results(
        "accuracy",
        "default",
        args.out,
        sizes=args.sizes,
        scenes=args.scenes,
        noise=args.noise,
        data=DATA,
        targets={"model_mean_angular_error_deg": TARGET_DEG, "depth_rel_rmse": TARGET_DEPTH},
    )
    cases = [
        {**DATA, "scene": sc, "size": n, "noise": sigma}
        for n in args.sizes
        for sigma in args.noise
        for sc in args.scenes
    ]
    scenes = [make(d) for d in cases]
    for dtype in ("float32", "float64"):
        for data, (scene, cfg) in zip(cases, scenes):
            cfg = cfg.model_copy(update={"fit": cfg.fit.model_copy(update={"dtype": dtype})})
            row = {
                "label": f"{data['scene']} {dtype}",
                "scene": data["scene"],
                "size": data["size"],
                "noise": data["noise"],
                "dtype": dtype,
                "seed": data["seed"],
                "config": {"data": data},
            }
            row.update(common.run_fit(scene, cfg, repeats=args.repeats, keep_result=True))
            result = row.pop("_result", None)
            if not row.get("failed"):
                row["cost"] = result.stages[-1].cost
                row["meets_targets"] = bool(
                    row["model_mean_angular_error_deg"] <= TARGET_DEG and row["depth_rel_rmse"] <= TARGET_DEPTH
                )
                if dtype == "float64":
                    row.update(evaluation_floor(scene, cfg, result.params))
            res.add(row)
            common.print_row(row, keys=("label", "size", "noise"))
            if "energy_at_float64_optimum_float32" in row:
                print(
                    f"    energy at the float64 optimum {row['energy_at_float64_optimum_float64']:.3g}, evaluated "
                    f"in float32 {row['energy_at_float64_optimum_float32']:.3g}",
                    flush=True,
                )
    res.save()
    print(f"wrote {args.out} in {res.doc['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
