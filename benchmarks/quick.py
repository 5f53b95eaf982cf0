"""Every quick preset of the benchmark issue in one command, timed: ``speed_accuracy``,
``stability``, ``scaling``, ``floor`` (after speed_accuracy: it converts its rows), and
``point_vs_area``, each ``--quick`` in a process of its own, then ``report.py``.

    python benchmarks/quick.py            # with the compile cache as it is ($SFS_JAX_CACHE)
    python benchmarks/quick.py --cold     # a fresh, empty compile cache: a first run on a new machine

Writes ``benchmarks/results/quick.json``: each script's wall time and exit status and the total
(the target: all of them together within 15 minutes on 2 cores).  A script that fails is
recorded and the others still run; the exit status is non-zero when any failed.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import common  # noqa: E402

SCRIPTS = ("speed_accuracy", "stability", "scaling", "floor", "point_vs_area")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cold", action="store_true", help="run with a fresh, empty JAX compile cache")
    ap.add_argument("--scripts", nargs="*", choices=SCRIPTS, help="run only these (default: all)")
    ap.add_argument("--no-report", action="store_true", help="do not rewrite docs/benchmarks.md afterwards")
    args = ap.parse_args(argv)
    env = dict(os.environ)
    tmp = None
    if args.cold:
        tmp = tempfile.TemporaryDirectory(prefix="sfs_jax_cold_cache_")
        env["SFS_JAX_CACHE"] = tmp.name
    res = common.Results("quick", "cold cache" if args.cold else "warm cache")
    res.doc["cache"] = "fresh and empty" if args.cold else env.get("SFS_JAX_CACHE", "~/.cache/sfs_jax/jax")
    failed = False
    total = 0.0
    for name in args.scripts or SCRIPTS:
        cmd = [sys.executable, str(HERE / f"{name}.py"), "--quick"]
        print(f"quick: {' '.join(cmd[1:])}", flush=True)
        t0 = time.perf_counter()
        rc = subprocess.call(cmd, env=env, cwd=HERE.parent)
        wall = time.perf_counter() - t0
        total += wall
        failed |= rc != 0
        res.add({"script": f"{name}.py --quick", "wall_s": wall, "rc": rc})
        print(f"quick: {name} took {wall / 60:.1f} min (rc {rc}); {total / 60:.1f} min so far", flush=True)
    res.doc["total_s"] = total
    res.save()
    print(f"quick: all presets {total / 60:.1f} min ({'cold' if args.cold else 'warm'} compile cache)", flush=True)
    if tmp is not None:
        tmp.cleanup()
    if not args.no_report:
        subprocess.call([sys.executable, str(HERE / "report.py")], cwd=HERE.parent)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
