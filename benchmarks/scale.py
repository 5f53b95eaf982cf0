"""Beyond one fit on one device: the throughput of fit_batch against one fit after another, one fit
over 1, 2 and 4 forced CPU devices, and a capture fitted in tiles.  Every point runs in a fresh
process (its own compile, its own peak RSS; forced devices need XLA_FLAGS before JAX starts).

    python benchmarks/scale.py                 # batches 1/4/16 at 128²; devices 1/2/4 at 512², 1024²
    python benchmarks/scale.py --quick         # batches 1/4 at 64²; devices 1/4 at 128²
    python benchmarks/scale.py --tiles 4096    # also: a 4096², 8-light sphere through fit.tiles: auto,
                                               # and 2x2 tiles of a 512² capture against its untiled fit
    python benchmarks/scale.py --only-cli 4    # sfs-jax fit-batch of 4 captures against 4 sfs-jax fit runs
    python benchmarks/scale.py --only-devices 512,1024   # 1 vs 4 devices at 128² (float32, float64),
                                               # 1/2/4 at 512² and 1024²: scale_devices.json

What forced CPU devices can and cannot show: ``--xla_force_host_platform_device_count=N`` makes N
XLA devices of one CPU; they share its cores (2 here) and its memory.  So the figures show that
the sharded program is correct (its depth against the one-device fit) and what the partitioning
costs (collectives, halo exchange, padding of uneven rows): they cannot show a speed-up, which
needs devices with their own compute and memory (GPUs, or hosts).  Peak RSS is the one process's,
all devices together.  Writes ``benchmarks/results/scale.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS, machine, now, write_json  # noqa: E402

#: each point's process: prints one JSON line
POINT = r"""
import json, resource, sys, time
import numpy as np
from benchmarks_common_setup import setup
jax = setup()
from sfs_jax.config import config_from_dict
from sfs_jax.fitting import fit_scene
from sfs_jax.fitting.batch import fit_batch
from sfs_jax.synthetic import make_scene

spec = json.loads(sys.argv[1])
kind, size = spec["kind"], spec["size"]
def cfg(**fit):
    return config_from_dict({"data": {"size": size}, "fit": {"max_steps": 30, **fit}, "loss": {"data": "l2"}})
def scene(seed=0, lights=8, kind="heightfield"):
    return make_scene(scene=kind, size=size, num_lights=lights, albedo="blobs", seed=seed, noise=0.005)
out = {}
if kind == "batch":
    n = spec["members"]
    scenes = [scene(s) for s in range(n)]
    t = time.perf_counter(); fit_batch(scenes, cfg(), log=None); out["first_s"] = time.perf_counter() - t
    t = time.perf_counter(); res = fit_batch(scenes, cfg(), log=None); out["batch_s"] = time.perf_counter() - t
    fit_scene(scenes[0], cfg(), log=None)  # compiled once, as the batch's second run
    t = time.perf_counter()
    for s in scenes:
        fit_scene(s, cfg(), log=None)
    out["sequential_s"] = time.perf_counter() - t
    out["mean_angular_error_deg"] = float(np.mean([r.metrics["mean_angular_error_deg"] for r in res]))
elif kind == "devices":
    s = scene()
    c = cfg(devices=spec["devices"], dtype=spec.get("dtype", "float32"))
    t = time.perf_counter(); r = fit_scene(s, c, log=None); out["wall_s"] = time.perf_counter() - t
    out.update(fit_s=r.timing["fit_s"], compile_s=r.timing["compile_s"], steps=sum(x.steps for x in r.stages))
    np.save(spec["depth_out"], r.depth)
elif kind == "tiles":
    s = scene(lights=spec.get("lights", 8), kind=spec.get("scene", "heightfield"))
    t = time.perf_counter()
    r = fit_scene(s, cfg(tiles=spec["tiles"], tile_overlap=spec.get("overlap", 16)), log=print)
    out["wall_s"] = time.perf_counter() - t
    out["tiles"] = {k: v for k, v in r.init.get("tiles", {}).items() if k != "offsets"}
    out["mean_angular_error_deg"] = r.metrics.get("mean_angular_error_deg")
    out["depth_rel_rmse"] = r.metrics.get("depth_rel_rmse")
    if spec.get("reference"):
        from sfs_jax.fitting.tiles import seam_figures, tile_boxes
        whole = fit_scene(s, cfg(), log=None)
        cores = [c for c, _ in tile_boxes(s.shape, r.init["tiles"]["per_side"], r.init["tiles"]["overlap"])]
        out["seams_vs_untiled"] = seam_figures(r.depth, r.normals, s.mask, cores, whole.depth, whole.normals)
        out["untiled_mean_angular_error_deg"] = whole.metrics.get("mean_angular_error_deg")
out["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps(out))
"""

#: where ``--log`` copies each point's output (None: nowhere)
LOG = None

SETUP = """
def setup():
    import jax
    import sfs_jax  # noqa: F401
    from sfs_jax.apps.commands import setup_jax_cache
    setup_jax_cache()
    return jax
"""


def run_point(spec: dict, devices: int = 1, timeout: float = 7200) -> dict:
    """One point in a fresh process (``devices`` forced CPU devices); its JSON line and the spec."""
    with tempfile.TemporaryDirectory() as d:
        Path(d, "benchmarks_common_setup.py").write_text(SETUP)
        env = {**os.environ, "PYTHONPATH": d + os.pathsep + os.environ.get("PYTHONPATH", "")}
        if devices > 1:
            env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
        t = time.perf_counter()
        log = Path(d, "stdout.txt")
        with open(log, "w") as f:  # the point's progress lines: ``tail -f`` it with --log
            done = subprocess.run(
                [sys.executable, "-u", "-c", POINT, json.dumps(spec)],
                env=env,
                stdout=f,
                stderr=subprocess.PIPE,
                text=True,
                timeout=timeout,
            )
        out = log.read_text()
        if LOG is not None:
            with open(LOG, "a") as f:
                f.write(out)
        row = {**{k: v for k, v in spec.items() if k != "depth_out"}, "process_s": time.perf_counter() - t}
        if done.returncode != 0:
            row["error"] = (done.stderr.strip().splitlines() or ["?"])[-1]
            return row
        row.update(json.loads(out.strip().splitlines()[-1]))
        return row


def batch_rows(size: int, members: list[int]) -> list[dict]:
    rows = []
    for n in members:
        r = run_point({"kind": "batch", "size": size, "members": n})
        if "batch_s" in r:
            r["scenes_per_min_batch"] = 60.0 * n / r["batch_s"]
            r["scenes_per_min_sequential"] = 60.0 * n / r["sequential_s"]
        rows.append(r)
        print(json.dumps(r), flush=True)
    return rows


def cli_rows(size: int, members: int) -> list[dict]:
    """What a user runs, default settings: ``sfs-jax fit-batch`` of ``members`` synthetic captures
    (heightfields of different seeds, 0.5 % noise) against one ``sfs-jax fit`` process per
    capture, each timed end to end (imports, start, compile or cache loads, fit, outputs).  The
    first fit-batch fills the persistent compile cache; the timed runs both find it warm."""
    rows = []
    with tempfile.TemporaryDirectory() as d:
        configs = []
        for seed in range(members):
            path = Path(d, f"capture{seed}.yaml")
            path.write_text(
                "data: {format: synthetic, scene: heightfield, "
                f"size: {size}, num_lights: 8, albedo: blobs, noise: 0.005, seed: {seed}}}\n"
            )
            configs.append(str(path))
        exe = [sys.executable, "-m", "sfs_jax"]

        def timed(args):
            t = time.perf_counter()
            done = subprocess.run(exe + args + ["--quiet"], capture_output=True, text=True)
            if done.returncode != 0:
                raise RuntimeError((done.stderr.strip().splitlines() or ["?"])[-1])
            return time.perf_counter() - t

        first = timed(["fit-batch", *configs, "--out", str(Path(d, "warm")), "--overwrite"])
        batch = timed(["fit-batch", *configs, "--out", str(Path(d, "batch")), "--overwrite"])
        separate = sum(
            timed(["fit", c, "--out", str(Path(d, f"one{i}")), "--overwrite"]) for i, c in enumerate(configs)
        )
        row = {
            "kind": "cli",
            "size": size,
            "members": members,
            "first_fit_batch_s": first,
            "fit_batch_s": batch,
            "separate_fits_s": separate,
            "batch_over_separate": batch / separate,
        }
        print(json.dumps(row), flush=True)
        rows.append(row)
    return rows


def device_rows(size: int, counts: list[int], dtype: str = "float32") -> list[dict]:
    import numpy as np

    rows, ref = [], None
    with tempfile.TemporaryDirectory() as d:
        for n in counts:
            path = str(Path(d, f"depth_{n}.npy"))
            spec = {"kind": "devices", "size": size, "devices": n, "depth_out": path, "dtype": dtype}
            r = run_point(spec, devices=n)
            if "error" not in r:
                z = np.load(path)
                if ref is None:
                    ref = z
                r["max_rel_depth_vs_1_device"] = float(np.max(np.abs(z - ref) / np.abs(ref)))
            rows.append(r)
            print(json.dumps(r), flush=True)
    return rows


NOTE = (
    "CPU figures on a shared 2-core machine (other work running; load average in the machine line). "
    "Forced CPU devices (XLA_FLAGS=--xla_force_host_platform_device_count=N) share the same 2 cores and "
    "memory: they show that the row-sharded fit is correct (max_rel_depth_vs_1_device) and what the "
    "partitioning costs; they cannot show a speed-up, which needs devices with their own compute (GPUs, hosts)."
)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="batches 1/4 at 64², devices 1/4 at 128²")
    ap.add_argument("--tiles", type=int, default=0, help="also fit a SIZE² 8-light capture through fit.tiles: auto")
    ap.add_argument("--skip-devices", action="store_true", help="batches only")
    ap.add_argument("--only-tiles", action="store_true", help="the tiled fits alone (with --tiles)")
    ap.add_argument("--only-cli", type=int, default=0, help="only sfs-jax fit-batch of N captures against N fits")
    ap.add_argument(
        "--only-devices",
        nargs="?",
        const="128",
        metavar="SIZES",
        help="only the forced-device rows: 1 against 4 devices at 128² (float32 and float64), and 1/2/4 "
        "devices (float32) at each further size of the comma list SIZES (default 128)",
    )
    ap.add_argument("--log", help="append each point's output to this file")
    args = ap.parse_args(argv)
    global LOG
    LOG = args.log
    t0 = time.perf_counter()
    doc = {"benchmark": "scale", "preset": "quick" if args.quick else "full", "machine": machine(), "started": now()}
    doc["note"] = NOTE
    if args.skip_devices:
        doc["parts"] = "batches only (--skip-devices)"
    rows = []
    if args.only_devices:
        parts = [(128, [1, 4], "float32"), (128, [1, 4], "float64")]
        parts += [
            (size, [1, 2, 4], "float32") for size in sorted({int(x) for x in args.only_devices.split(",")} - {128})
        ]
        for size, counts, dtype in parts:
            rows += device_rows(size, counts, dtype)
            # the rows so far survive an interrupted run (the 1024² points take most of an hour)
            doc.update(rows=rows, wall_s=time.perf_counter() - t0)
            write_json(RESULTS / "scale_devices.json", doc)
        return 0
    if args.only_cli:
        rows = cli_rows(64 if args.quick else 128, args.only_cli)
        doc.update(rows=rows, wall_s=time.perf_counter() - t0)
        write_json(RESULTS / "scale_cli.json", doc)
        return 0
    if not args.only_tiles:
        rows += batch_rows(64, [1, 4]) if args.quick else batch_rows(128, [1, 4, 16])
    if not (args.skip_devices or args.only_tiles):
        sizes = [(128, [1, 4])] if args.quick else [(128, [1, 4]), (512, [1, 2, 4]), (1024, [1, 2, 4])]
        for size, counts in sizes:
            rows += device_rows(size, counts)
    if args.tiles:
        for spec in (
            # a sphere: the generator ray-marches a heightfield, 18 min at 4096² on 2 cores
            {"kind": "tiles", "size": args.tiles, "tiles": "auto", "lights": 8, "scene": "sphere"},
            {"kind": "tiles", "size": 512, "tiles": 2, "reference": True},
        ):
            r = run_point(spec)
            print(json.dumps(r), flush=True)
            rows.append(r)
    doc["rows"] = rows
    doc["wall_s"] = time.perf_counter() - t0
    path = RESULTS / ("scale_tiles.json" if args.only_tiles else "scale.json")
    write_json(path, doc)
    print(f"wrote {path}; {NOTE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
