"""Ctrl-C at random moments: SIGINT (and SIGTERM) sent at a random time during runs of a small
fit with a cold compile cache, each of which must exit 130 (143) and leave nothing behind: no
output folder, no temporary folder beside it.

    python benchmarks/signals.py                 # 20 SIGINT runs, then 4 SIGTERM runs
    python benchmarks/signals.py --runs 5 --term 0

A run that ends before its signal is sent is counted apart (it must exit 0 with a complete
folder).  Writes ``benchmarks/results/signals.json``; the exit status is 1 when any run failed.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
FIT = ["-m", "sfs_jax", "fit", "--demo", "--set", "data.size=32", "--set", "fit.max_steps=10"]


def one_run(sig: int, delay: float, root: Path) -> dict:
    """A cold-cache fit into ``root/out``, sent ``sig`` after ``delay`` seconds."""
    env = {**os.environ, "SFS_JAX_CACHE": str(root / "cache")}
    out = root / "out"
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, *FIT, "--out", str(out)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        proc.wait(timeout=delay)
        sent = False
    except subprocess.TimeoutExpired:
        proc.send_signal(sig)
        sent = True
    stdout, stderr = proc.communicate(timeout=120)
    left = sorted(p.name for p in root.iterdir() if p.name != "cache")
    expected = {signal.SIGINT: 130, signal.SIGTERM: 143}[sig] if sent else 0
    complete = (out / "report.json").is_file()
    ok = proc.returncode == expected and (left == [] if sent else (left == ["out"] and complete))
    return {
        "signal": signal.Signals(sig).name,
        "delay_s": round(delay, 2),
        "sent": sent,
        "exit": proc.returncode,
        "expected": expected,
        "left_behind": left,
        "seconds": round(time.perf_counter() - t0, 2),
        "last_line": (stderr.strip().splitlines() or [""])[-1],
        "ok": ok,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=20, help="SIGINT runs (default 20)")
    ap.add_argument("--term", type=int, default=4, help="SIGTERM runs (default 4)")
    ap.add_argument("--max-delay", type=float, default=25.0, help="signals at uniform times in [0.2, this] s")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rng = random.Random(args.seed)
    rows = []
    for sig, n in ((signal.SIGINT, args.runs), (signal.SIGTERM, args.term)):
        for i in range(n):
            with tempfile.TemporaryDirectory(prefix="sfs_jax_signals_") as tmp:
                row = one_run(sig, rng.uniform(0.2, args.max_delay), Path(tmp))
            rows.append(row)
            print(
                f"{row['signal']} at {row['delay_s']:5.2f} s: exit {row['exit']} (expected {row['expected']}), "
                f"left {row['left_behind'] or 'nothing'} -> {'ok' if row['ok'] else 'FAILED'}",
                flush=True,
            )
    failed = [r for r in rows if not r["ok"]]
    sent = sum(r["sent"] for r in rows)
    print(f"{len(rows)} runs, {sent} interrupted, {len(rows) - sent} finished first, {len(failed)} failed")
    (HERE / "results").mkdir(exist_ok=True)
    (HERE / "results" / "signals.json").write_text(
        json.dumps({"benchmark": "signals", "rows": rows, "failed": len(failed)}, indent=1)
    )
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
