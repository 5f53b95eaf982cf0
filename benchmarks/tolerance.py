"""Accuracy against the LM's stopping tolerance: where the default ``fit.rtol`` / ``fit.atol``
should sit.

    python benchmarks/tolerance.py --quick   # 64² and 128² synthetic scenes (~15 min cold)
    python benchmarks/tolerance.py           # + 256², and the Mitsuba dev renders as a capture comes

Each scene is fitted with the default stages (L2 warm start, robust stage) at each (rtol, atol,
ftol), everything else at its default, as a user runs it: the working distance estimated (no
truth in the start), noise as stated.  A row gives the LM steps of every stage, the fit time
(post-compile, median of ``--repeats``) and the mean angular error against the true normals.
The tolerance is accurate enough where the error is within 1 % (or 0.005°) of the strictest
pair's.  Writes ``benchmarks/results/tolerance.json``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402

#: (rtol, atol, ftol): the step test strictest first, then the cost test (ftol) at the default rtol
TOLERANCES = [
    (1e-6, 1e-7, 0.0),
    (1e-5, 1e-6, 0.0),
    (1e-4, 1e-5, 0.0),
    (1e-3, 1e-4, 0.0),
    (1e-5, 1e-6, 1e-4),
    (1e-5, 1e-6, 1e-3),
]

#: label: (scene options, loss options); the noise-free L2 sphere is issue 3's precision case
SYNTHETIC = {
    "demo heightfield (sfs-jax fit --demo)": (
        dict(scene="heightfield", num_lights=8, albedo="blobs", noise=0.005, light_polar_deg=40.0),
        {},
    ),
    "sphere, blobs, 0.5 % noise": (dict(scene="sphere", num_lights=8, albedo="blobs", noise=0.005), {}),
    "sphere, blobs, noise-free, L2": (dict(scene="sphere", num_lights=8, albedo="blobs", noise=0.0), {"data": "l2"}),
}
MITSUBA = ["sphere_point_diffuse", "heightfield_point_diffuse"]


def synthetic_rows(sizes, repeats, quick):
    for label, (data, loss) in SYNTHETIC.items():
        for size in sizes:
            for rtol, atol, ftol in TOLERANCES:
                yield common.synthetic_fit(
                    {**data, "size": size},
                    fit={"rtol": rtol, "atol": atol, "ftol": ftol},
                    loss=dict(loss),
                    repeats=repeats,
                    label=label,
                    rtol=rtol,
                    atol=atol,
                    ftol=ftol,
                )


def mitsuba_rows(repeats):
    from sfs_jax.config import config_from_dict
    from sfs_jax.io.mitsuba import load_mitsuba

    root = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "mitsuba_dev"
    for name in MITSUBA:
        folder = root / name
        if not folder.is_dir():
            print(f"skipped {name}: {folder} is absent (the shared data sits beside the clone)")
            continue
        scene = load_mitsuba(folder)  # as a capture comes: images, mask, scene.json
        for rtol, atol, ftol in TOLERANCES:
            cfg = config_from_dict(
                {"data": {"format": "mitsuba", "path": str(folder)}, "fit": {"rtol": rtol, "atol": atol, "ftol": ftol}}
            )
            row = {"label": f"mitsuba {name}", "size": scene.shape[0], "rtol": rtol, "atol": atol, "ftol": ftol}
            row.update(common.run_fit(scene, cfg, repeats=repeats))
            yield row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="64² and 128² synthetic scenes only")
    ap.add_argument("--repeats", type=int, default=2, help="timed runs per row (median)")
    ap.add_argument("--out", type=Path, default=common.RESULTS / "tolerance.json")
    args = ap.parse_args(argv)
    common.setup_jax()
    res = common.Results("tolerance", "quick" if args.quick else "full", path=args.out)
    sizes = [64, 128] if args.quick else [64, 128, 256]
    rows = synthetic_rows(sizes, args.repeats, args.quick)
    if not args.quick:
        rows = (r for gen in (rows, mitsuba_rows(args.repeats)) for r in gen)
    for row in rows:
        res.add(row)
        err = row.get("mean_angular_error_deg")
        print(
            f"{row['label']:42s} {row['size']:4d}  rtol {row['rtol']:.0e}  ftol {row['ftol']:.0e}  steps {row.get('steps', '–'):>4}  "
            f"fit {common.fmt(row.get('fit_s'))} s  error {common.fmt(err, '.4f')}°  {row.get('stages', '')}",
            flush=True,
        )
    print(f"wrote {res.path}")


if __name__ == "__main__":
    main()
