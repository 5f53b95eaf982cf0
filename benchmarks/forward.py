"""Forward-model benchmark: compile time, one forward render and one forward + VJP (w.r.t.
depth and albedo), per megapixel·light, for K point lights, Lambert and Blinn–Phong.

    python benchmarks/forward.py [--quick] [--lights 8] [--repeats 5] [--float64]

Prints a table and appends JSON rows to benchmarks/results/forward.json.  Times are medians of
``--repeats`` runs after one warm-up run, each ended by ``block_until_ready``.  A benchmark
prints and saves; it asserts nothing about time.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from sfs_jax.model.camera import PinholeCamera
from sfs_jax.model.lights import PointLight, stack
from sfs_jax.model.reflectance import Material
from sfs_jax.model.render import SceneParams, render

RESULTS = Path(__file__).parent / "results" / "forward.json"


def make_scene(size: int, k: int, lobe: str, dtype):
    """A sphere-capped bump in front of a plane, a round mask, k point lights on a ring."""
    f = 1.2 * size
    cam = PinholeCamera(f, f, (size - 1) / 2, (size - 1) / 2)
    v, u = np.mgrid[0:size, 0:size].astype(np.float64)
    rr = ((u - size / 2) ** 2 + (v - size / 2) ** 2) / (0.4 * size) ** 2
    depth = 3.0 - 0.8 * np.sqrt(np.clip(1.0 - rr, 0.0, None))
    mask = rr < 1.3
    rng = np.random.default_rng(0)
    albedo = rng.uniform(0.3, 0.9, (size, size))
    angles = 2 * np.pi * np.arange(k) / k
    lights = stack([PointLight((np.cos(a), np.sin(a), 0.0), intensity=4.0) for a in angles])
    material = Material(albedo.astype(dtype), specular=0.3, shininess=16.0, ambient=0.01, lobe=lobe)
    params = SceneParams(jnp.asarray(depth, dtype), material, lights, jnp.ones(k, dtype))
    return params, cam, jnp.asarray(mask)


def _time(fn, *args, repeats: int):
    """Compile time (first call, lowering + compilation + one run) and the median run time."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(fn(*args))  # warm-up
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        runs.append(time.perf_counter() - t0)
    return compile_s, statistics.median(runs), runs


def bench(size: int, k: int, lobe: str, dtype, repeats: int):
    params, cam, mask = make_scene(size, k, lobe, dtype)

    forward = eqx.filter_jit(lambda p: render(p, cam, mask))

    def loss(depth, albedo):
        p = eqx.tree_at(lambda p: (p.depth, p.material.albedo), params, (depth, albedo))
        return render(p, cam, mask)

    @eqx.filter_jit
    def forward_vjp(depth, albedo, cotangent):
        images, pullback = jax.vjp(loss, depth, albedo)
        return images, pullback(cotangent)

    cot = jnp.ones((k, size, size), dtype)
    c_fwd, t_fwd, runs_fwd = _time(forward, params, repeats=repeats)
    c_vjp, t_vjp, runs_vjp = _time(forward_vjp, params.depth, params.material.albedo, cot, repeats=repeats)
    mpx_lights = size * size * k / 1e6
    return {
        "size": size,
        "lights": k,
        "lobe": lobe,
        "compile_forward_s": c_fwd,
        "compile_forward_vjp_s": c_vjp,
        "forward_s": t_fwd,
        "forward_vjp_s": t_vjp,
        "forward_s_per_mpx_light": t_fwd / mpx_lights,
        "forward_vjp_s_per_mpx_light": t_vjp / mpx_lights,
        "forward_runs_s": runs_fwd,
        "forward_vjp_runs_s": runs_vjp,
    }


def machine() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            names = [line.split(":", 1)[1].strip() for line in fh if line.startswith("model name")]
        cpu = names[0] if names else cpu
    except OSError:
        pass
    dev = jax.devices()[0]
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "cores_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "backend": jax.default_backend(),
        "device": getattr(dev, "device_kind", str(dev)),
        "jax": jax.__version__,
        "python": platform.python_version(),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="256² only")
    ap.add_argument("--lights", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--float64", action="store_true", help="run in float64 (default float32)")
    ap.add_argument("--output", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    if args.repeats < 5:
        ap.error("--repeats must be at least 5 (the figures are medians)")
    if args.float64:
        jax.config.update("jax_enable_x64", True)
    dtype = jnp.float64 if args.float64 else jnp.float32
    sizes = [256] if args.quick else [256, 512]
    info = machine()
    stamp = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    print(
        f"# {info['cpu']}, {info['cores_usable']}/{info['cores']} cores, {info['backend']} ({info['device']}), "
        f"jax {info['jax']}, {jnp.dtype(dtype).name}, K={args.lights}, median of {args.repeats}"
    )
    print(
        f"{'size':>5} {'lobe':>12} {'compile f':>10} {'compile f+vjp':>14} {'forward':>9} {'fwd+vjp':>9} "
        f"{'fwd s/(Mpx·light)':>18} {'f+vjp s/(Mpx·light)':>20}"
    )
    rows = []
    for size in sizes:
        for lobe in ("none", "blinn_phong"):
            r = bench(size, args.lights, lobe, dtype, args.repeats)
            r.update(info, dtype=jnp.dtype(dtype).name, repeats=args.repeats, timestamp=stamp)
            rows.append(r)
            print(
                f"{size:>5} {lobe:>12} {r['compile_forward_s']:>9.2f}s {r['compile_forward_vjp_s']:>13.2f}s "
                f"{r['forward_s'] * 1e3:>7.1f}ms {r['forward_vjp_s'] * 1e3:>7.1f}ms "
                f"{r['forward_s_per_mpx_light']:>18.4f} {r['forward_vjp_s_per_mpx_light']:>20.4f}",
                flush=True,
            )
    args.output.parent.mkdir(parents=True, exist_ok=True)
    old = json.loads(args.output.read_text()) if args.output.exists() else []
    args.output.write_text(json.dumps(old + rows, indent=1) + "\n")
    print(f"# wrote {len(rows)} rows to {args.output}")


if __name__ == "__main__":
    main()
