"""Peak memory against the estimate of :mod:`sfs_jax.memory`: ``sfs-jax fit`` of the demo scene
at several sizes and light counts (each in a process of its own; peak RSS from its report), and
rendering synthetic stacks alone.

    python benchmarks/memory.py            # fits 64²..384², renders up to 1024²×32
    python benchmarks/memory.py --quick    # two fits, one render

Writes ``benchmarks/results/memory.json``; prints measured and estimated MiB side by side.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from sfs_jax.memory import fit_peak_bytes, synthetic_peak_bytes

HERE = Path(__file__).resolve().parent
FITS = [(64, 8), (128, 8), (256, 8), (128, 32), (256, 32), (384, 16)]
RENDERS = [(512, 64), (1024, 32)]
RENDER = """
import resource, sys
from sfs_jax.synthetic import make_scene
s, k = int(sys.argv[1]), int(sys.argv[2])
make_scene(scene="heightfield", size=s, num_lights=k, light_type="point", albedo="blobs", noise=0.005)
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
"""


def fit_peak_mib(size: int, lights: int) -> tuple[float, int]:
    """Peak RSS (MiB) of a 3-step demo fit, and its bounding-box pixels."""
    with tempfile.TemporaryDirectory() as d:
        cmd = [sys.executable, "-m", "sfs_jax", "fit", "--demo", "-q", "--out", f"{d}/o"]
        for item in (f"data.size={size}", f"data.num_lights={lights}", "fit.max_steps=3"):
            cmd += ["--set", item]
        subprocess.run(cmd, check=True, capture_output=True)
        rep = json.loads(Path(d, "o", "report.json").read_text())
    return rep["machine"]["peak_rss_mib"], rep["scene"]["height"] * rep["scene"]["width"]


def render_peak_mib(size: int, lights: int) -> float:
    out = subprocess.run(
        [sys.executable, "-c", RENDER, str(size), str(lights)], check=True, capture_output=True, text=True
    )
    return float(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    fits, renders = (FITS[:2], RENDERS[:1]) if args.quick else (FITS, RENDERS)
    rows = []
    for size, lights in fits:
        peak, _ = fit_peak_mib(size, lights)
        est = fit_peak_bytes(size * size, lights) / 2**20
        rows.append({"kind": "fit", "size": size, "lights": lights, "peak_mib": peak, "estimate_mib": est})
        print(f"fit    {size:5d}² × {lights:3d} lights: peak {peak:7.0f} MiB, estimate {est:7.0f} MiB", flush=True)
    for size, lights in renders:
        peak = render_peak_mib(size, lights)
        est = synthetic_peak_bytes(size, size, lights) / 2**20
        rows.append({"kind": "render", "size": size, "lights": lights, "peak_mib": peak, "estimate_mib": est})
        print(f"render {size:5d}² × {lights:3d} lights: peak {peak:7.0f} MiB, estimate {est:7.0f} MiB", flush=True)
    under = [r for r in rows if r["estimate_mib"] < r["peak_mib"]]
    print(f"{len(rows)} rows; the estimate is below the measured peak in {len(under)}")
    (HERE / "results").mkdir(exist_ok=True)
    (HERE / "results" / "memory.json").write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
