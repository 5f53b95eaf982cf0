"""Issue 24: normal integration against Bilateral Normal Integration's figures (Cao et al. 2022)
on its six DiLiGenT objects (``../shared/data/normal_integration``): the mean absolute depth
error in mm after the median scale fit (``sfs_jax.integration.depth_error_after_scale``), per
method, with the solve time.

    python benchmarks/integration.py                        # masked Poisson and bilateral, 6 objects
    python benchmarks/integration.py --objects cat --methods bilateral

BiNI's column is the figure of its own code quoted in the issue (not rerun here).  Writes
``benchmarks/results/integration.json``; rows carry the object, method, error, seconds and, for
the bilateral method, its reweighting steps and the share of pixels it marks as discontinuous
(strength > 0.5).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import imageio.v3 as iio
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402
import jax  # noqa: E402

from sfs_jax.integration import bilateral_integrate_normals, depth_error_after_scale, integrate_normals  # noqa: E402
from sfs_jax.integration_bilateral import discontinuity_strength  # noqa: E402
from sfs_jax.model.camera import PinholeCamera  # noqa: E402

DATA = common.ROOT.parent / "shared" / "data" / "normal_integration"
OBJECTS = ("bear", "buddha", "cat", "cow", "pot1", "pot2")
#: BiNI's own code, as the issue quotes it (mm)
BINI_MM = {"bear": 0.334, "buddha": 1.098, "cat": 0.074, "cow": 0.058, "pot1": 0.635, "pot2": 0.220}


def load_object(folder: Path):
    """Normals (OpenCV frame), mask, true depth (mm) and camera of one object: ``normal_map.png``
    stores (n_x, -n_y, -n_z) as (RGB/255)·2 - 1 (see tests/test_integration.py)."""
    rgb = iio.imread(folder / "normal_map.png").astype(np.float64)
    n = (rgb / 255.0 * 2.0 - 1.0) * np.array([1.0, -1.0, -1.0])
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    mask = iio.imread(folder / "mask.png") > 0
    mask = mask if mask.ndim == 2 else mask[..., 0]
    depth = np.load(folder / "depth_gt.npz")["depth_gt"].astype(np.float64)
    K = np.loadtxt(folder / "K.txt")
    return n, mask, depth, PinholeCamera(K[0, 0], K[1, 1], K[0, 2], K[1, 2])


def run_one(name: str, method: str, k: float) -> dict:
    with jax.enable_x64(True):
        n, mask, depth, cam = load_object(DATA / name)
        med = float(np.median(depth[mask]))
        row = {"object": name, "method": method, "pixels": int(mask.sum()), "bini_mm": BINI_MM[name]}
        t0 = time.perf_counter()
        if method == "bilateral":
            z, weights = bilateral_integrate_normals(n, mask, cam, median_depth=med, k=k)
            row.update(
                k=k,
                iterations=weights.iterations,
                discontinuous_fraction=float(np.mean(discontinuity_strength(weights, mask)[mask] > 0.5)),
            )
        else:
            z = integrate_normals(n, mask, cam, method=method, median_depth=med)
        z = np.asarray(z)
        row["seconds"] = time.perf_counter() - t0
        row["mae_mm"] = depth_error_after_scale(z, depth, mask)
        row["beats_bini"] = row["mae_mm"] < BINI_MM[name]
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--objects", nargs="+", default=list(OBJECTS), choices=OBJECTS)
    ap.add_argument("--methods", nargs="+", default=["masked_poisson", "bilateral"])
    ap.add_argument("--k", type=float, default=2.0, help="bilateral weight sharpness")
    args = ap.parse_args(argv)
    if not DATA.is_dir():
        print(f"{DATA} not found: the benchmark needs ../shared/data/normal_integration")
        return 1
    common.setup_jax()
    res = common.Results("integration", "default", bini_mm=BINI_MM)
    for name in args.objects:
        for method in args.methods:
            try:
                row = run_one(name, method, args.k)
            except Exception as exc:  # a sweep never stops on one row
                row = {"object": name, "method": method, "failed": repr(exc)}
            res.add(row)
            print(
                f"{name:7s} {method:15s} {common.fmt(row.get('mae_mm'), '.3f'):>7s} mm"
                f" (BiNI {BINI_MM[name]:.3f}) {common.fmt(row.get('seconds'), '.2f')} s"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
