"""Where the compile time of a fit goes, and what the cache and the shape buckets save.

    python benchmarks/compile.py --quick    # components at 64²; fits at 64² and 128², 112² after 120²
    python benchmarks/compile.py            # components at 64² and 128²; fits 32² … 256², UW cat
    python benchmarks/compile.py --only demo_cli bucket   # some parts (components fits demo_cli bucket uw)

Parts (rows of ``benchmarks/results/compile.json``, chart ``compile.png``):

* ``components``: the structured LM's pieces lowered and compiled one by one, on the demo's
  problem (its first solve, captured): lowering and XLA compile seconds and the optimised HLO's
  line count (the size that compile time follows), for the residuals, their linearisation (what
  optimistix evaluates), the step's query (per-pixel blocks, stencil assembly), the step (damping,
  the albedo's elimination, the multigrid hierarchy, PCG with the V-cycle), the pieces of the
  step, and the whole solve.  One process, no persistent cache.
* ``fits``: ``fit_scene`` of the synthetic sphere (8 lights, noise-free) per configuration —
  Lambert and Blinn–Phong, point, sphere and spot lights, coarse-to-fine, ``model: auto`` — and
  size, each in a fresh process with an empty compile cache (``cold``), then again in a fresh
  process with the cache it left (``warm``): the fit's own compile seconds (every stage and the
  working-distance trials) and the process's wall time.
* ``demo_cli``: ``sfs-jax fit --demo`` end to end (a fresh process, an empty cache).
* ``bucket``: a 120² fit, then a 112² one in the same process (directional lights, L2: one
  stage program): both crops are padded to one bucket (104²), so the second compiles nothing.
* ``uw``: the UW cat capture (``configs/fit/uw_cat.yaml``, 12 images 340×512, Lambert), cold.

Timings are of a shared machine: compare rows of one run only.  Nothing here asserts on time.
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

import common  # noqa: E402

#: configurations of the ``fits`` part: (label, model, fit, loss) over the speed scene
CONFIGS = {
    "lambert point": ({"light": "point"}, {}, {}),
    "blinn_phong point": ({"light": "point", "reflectance": "blinn_phong"}, {}, {}),
    "lambert sphere": ({"light": "sphere"}, {}, {}),
    "lambert spot": ({"light": "spot"}, {}, {}),
    "coarse_to_fine": ({"light": "point"}, {"coarse_to_fine": 2}, {}),
    "auto": ({"light": "auto", "reflectance": "auto"}, {}, {}),
}
QUICK_CONFIGS = ("lambert point", "blinn_phong point", "coarse_to_fine")
#: the ``bucket`` part's fits: the speed scene under 8 directional lights (no working-distance
#: trials), L2 — one stage program, so the rows show the bucket alone
BUCKET_SPEC = {"data": {"light_type": "directional"}, "model": {}, "fit": {}, "loss": {"data": "l2"}}


# --------------------------------------------------------------------------- children


def _capture_first_solve(size: int):
    """(solver, free0, problem) of the demo config's first solve at ``size`` (its first
    working-distance trial), captured at the compile cache and not run."""
    from importlib.resources import files

    import sfs_jax.fitting.stages as stages
    from sfs_jax.config import load_config
    from sfs_jax.fitting import fit_scene
    from sfs_jax.io.load import load_scene

    cap = {}

    class Captured(Exception):
        pass

    def capture(solver, free0, problem, max_steps, announce=None):
        cap.update(solver=solver, free0=free0, problem=problem)
        raise Captured

    cfg = load_config(str(files("sfs_jax.config") / "demo.yaml"))
    cfg = cfg.model_copy(update={"data": cfg.data.model_copy(update={"size": size})})
    orig, stages.compiled_solve = stages.compiled_solve, capture
    try:
        fit_scene(load_scene(cfg), cfg, log=None)
    except Captured:
        pass
    finally:
        stages.compiled_solve = orig
    return cap["solver"], cap["free0"], cap["problem"]


def _lower_compile(fn, *args) -> dict:
    import equinox as eqx

    t0 = time.perf_counter()
    lowered = eqx.filter_jit(fn).lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    text = compiled.compiled.as_text()
    cost = compiled.compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) and cost else cost
    return {
        "lower_s": t1 - t0,
        "compile_s": t2 - t1,
        "hlo_lines": text.count("\n"),
        "flops": (cost or {}).get("flops") if isinstance(cost, dict) else None,
    }


def components_child(size: int) -> list:
    """The components' rows (see the module docstring), in this process, without a cache."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    import sfs_jax  # noqa: F401
    from sfs_jax.energy import residuals
    from sfs_jax.solvers import multigrid as mg
    from sfs_jax.solvers import solve_least_squares
    from sfs_jax.solvers.structured import Elimination, local_fields, pcg
    from sfs_jax.solvers.structured.layout import gauss_newton_blocks

    solver, y, prob = _capture_first_solve(size)
    d = solver.descent
    st0 = d.bind(prob).init(y, None)
    st = eqx_call(lambda y, p, s: d.bind(p).query(y, None, s), y, prob, st0)
    Sd = d.bind(prob)._damped(st.stencil, jnp.asarray(1e-3))
    fields = local_fields(d.layout, prob)
    S = Elimination(Sd, fields, prob.mask).stencil
    mask = prob.mask
    levels = mg.num_coarse_levels(mask.shape, d.multigrid)
    inv = mg.block_inverse(S[12], mask)
    hier = mg.build_hierarchy(S, mask, levels, fine_inv=inv)
    b = jnp.ones((S.shape[1],) + mask.shape, S.dtype)
    no_mg = dataclasses.replace(d, multigrid=0)
    parts = [
        ("residuals", lambda y, p: residuals(y, p), (y, prob)),
        ("linearize", lambda y, p: jax.linearize(lambda yy: residuals(yy, p), y)[1](y), (y, prob)),
        ("query", lambda y, p, s: d.bind(p).query(y, None, s), (y, prob, st0)),
        ("query: per-pixel blocks", lambda y, p: gauss_newton_blocks(d.layout, y, p), (y, prob)),
        ("step", lambda p, s: d.bind(p).step(jnp.asarray(1.0), s), (prob, st)),
        ("step without multigrid", lambda p, s: no_mg.bind(p).step(jnp.asarray(1.0), s), (prob, st)),
        ("step: elimination", lambda S, m: Elimination(S, fields, m).stencil, (Sd, mask)),
        (f"step: hierarchy ({levels} levels)", lambda S, m: mg.build_hierarchy(S, m, levels), (S, mask)),
        ("step: V-cycle", lambda h, S, i, m, b: mg.v_cycle(h, S, i, m, b), (hier, S, inv, mask, b)),
        (
            "step: PCG + V-cycle",
            lambda h, S, i, m, b: pcg(
                lambda x: mg.apply_stencil(S, x), b, lambda r: mg.v_cycle(h, S, i, m, r), d.cg_steps, d.cg_rtol
            )[0],
            (hier, S, inv, mask, b),
        ),
        ("step: one stencil product", lambda S, b: mg.apply_stencil(S, b), (S, b)),
        ("whole solve", lambda s, y, p: solve_least_squares(s, y, p, 30), (solver, y, prob)),
    ]
    rows = []
    for name, fn, args in parts:
        row = {"part": "components", "component": name, "size": size, "grid": list(mask.shape)}
        row.update(_lower_compile(fn, *args))
        print(
            f"{size}² {name:<28} lower {row['lower_s']:6.2f} s  compile {row['compile_s']:6.2f} s  "
            f"HLO {row['hlo_lines']:6d} lines",
            flush=True,
        )
        rows.append(row)
    return rows


def eqx_call(fn, *args):
    import equinox as eqx

    return eqx.filter_jit(fn)(*args)


def fit_child(spec: dict) -> dict:
    """One or more fits in this process (``spec["sizes"]``), each row its compile and fit
    seconds, stage by stage, and the compile cache's program count after it."""
    common.setup_jax(cache=True)
    from sfs_jax.fitting import fit_scene
    from sfs_jax.solvers import num_compiled

    out = []
    for size in spec["sizes"]:
        data = {**common.SPHERE_BLOBS, **spec.get("data", {}), "size": size}
        scene, cfg, _ = common.scene_and_config(data, spec["model"], spec["fit"], spec["loss"])
        t0 = time.perf_counter()
        res = fit_scene(scene, cfg, log=None)
        out.append(
            {
                "size": size,
                "config": spec,
                "grid": res.init.get("levels", [[None]])[-1],
                "fit_wall_s": time.perf_counter() - t0,
                **res.timing,
                "stages": [
                    {"name": s.name, "steps": s.steps, "fit_s": s.seconds, "compile_s": s.compile_seconds}
                    for s in res.stages
                ],
                "programs": num_compiled(),
                "mean_angular_error_deg": res.metrics.get("mean_angular_error_deg"),
            }
        )
        print(json.dumps(common._clean({"fits": out})), flush=True)  # what a timeout leaves
    return {"fits": out}


# --------------------------------------------------------------------------- parent


def _run(args: list, env: dict, timeout: float) -> tuple[dict | None, float, str]:
    t0 = time.perf_counter()
    try:
        p = subprocess.run(args, capture_output=True, text=True, timeout=timeout, env=env, cwd=common.ROOT)
    except subprocess.TimeoutExpired as e:
        out = e.stdout.decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
        last = [ln for ln in out.splitlines() if ln.startswith("{")]
        return (json.loads(last[-1]) if last else None), time.perf_counter() - t0, "timeout"
    wall = time.perf_counter() - t0
    last = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    if p.returncode != 0 or not last:
        return None, wall, f"exit {p.returncode}: {p.stderr.strip().splitlines()[-1] if p.stderr.strip() else ''}"[:300]
    return json.loads(last[-1]), wall, ""


def _env(cache: Path) -> dict:
    env = dict(os.environ)
    env["SFS_JAX_CACHE"] = str(cache)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    return env


def fit_rows(label: str, model, fit, loss, sizes, timeout: float, warm: bool = True) -> list:
    rows = []
    spec = {"model": model, "fit": fit, "loss": loss}
    for size in sizes:
        with tempfile.TemporaryDirectory(prefix="sfs_jax_cache_") as cache:
            for state in ("cold", "warm") if warm else ("cold",):
                doc, wall, err = _run(
                    [sys.executable, __file__, "--child-fit", json.dumps({**spec, "sizes": [size]})],
                    _env(Path(cache)),
                    timeout,
                )
                row = {"part": "fits", "label": label, "size": size, "cache": state, "process_wall_s": wall}
                row["config"] = spec
                if doc is None:
                    row["failed"] = err
                else:
                    row.update(doc["fits"][0])
                print(
                    f"{label:<18} {size:4d}² {state}: compile {common.fmt(row.get('compile_s'))} s  "
                    f"wall {wall:.1f} s  {row.get('failed') or ''}",
                    flush=True,
                )
                rows.append(row)
    return rows


def bucket_rows(timeout: float) -> list:
    """120² then 112² in one process, with buckets (the default); and each alone unpadded."""
    rows = []
    with tempfile.TemporaryDirectory(prefix="sfs_jax_cache_") as cache:
        spec = {**BUCKET_SPEC, "sizes": [120, 112]}
        doc, wall, err = _run([sys.executable, __file__, "--child-fit", json.dumps(spec)], _env(Path(cache)), timeout)
        fits = (doc or {}).get("fits", [])
        for i, f in enumerate(fits + [{}] * (2 - len(fits))):
            row = {"part": "bucket", "label": ["120² first", "112² after 120²"][i], "process_wall_s": wall, **f}
            if not f:
                row["failed"] = err
            print(
                f"bucket {row['label']}: grid {row.get('grid')} compile {common.fmt(row.get('compile_s'))} s "
                f"fit {common.fmt(row.get('fit_s'))} s  programs {row.get('programs')}",
                flush=True,
            )
            rows.append(row)
    return rows


def demo_row(timeout: float) -> dict:
    with tempfile.TemporaryDirectory(prefix="sfs_jax_cache_") as cache, tempfile.TemporaryDirectory() as out:
        cli = str(Path(sys.executable).parent / "sfs-jax")
        t0 = time.perf_counter()
        p = subprocess.run(
            [cli, "fit", "--demo", "--out", out, "--overwrite"],
            capture_output=True,
            text=True,
            timeout=timeout,
            env=_env(Path(cache)),
        )
        wall = time.perf_counter() - t0
    done = [ln for ln in (p.stdout + p.stderr).splitlines() if ln.startswith("done in")]
    row = {"part": "demo_cli", "label": "sfs-jax fit --demo", "cache": "cold", "process_wall_s": wall, "done": done}
    if p.returncode:
        row["failed"] = f"exit {p.returncode}"
    print(f"demo: wall {wall:.1f} s  {done[-1] if done else row.get('failed')}", flush=True)
    return row


def uw_row(timeout: float) -> dict | None:
    cfg = common.ROOT / "configs" / "fit" / "uw_cat.yaml"
    if not cfg.exists():
        return None
    with tempfile.TemporaryDirectory(prefix="sfs_jax_cache_") as cache, tempfile.TemporaryDirectory() as out:
        cli = str(Path(sys.executable).parent / "sfs-jax")
        t0 = time.perf_counter()
        p = subprocess.run(
            [cli, "fit", str(cfg), "--out", out, "--overwrite"],
            capture_output=True,
            text=True,
            timeout=timeout,
            env=_env(Path(cache)),
            cwd=common.ROOT,
        )
        wall = time.perf_counter() - t0
    done = [ln for ln in (p.stdout + p.stderr).splitlines() if ln.startswith("done in")]
    row = {"part": "uw", "label": "UW cat (cold)", "cache": "cold", "process_wall_s": wall, "done": done}
    if p.returncode:
        row["failed"] = f"exit {p.returncode}: {(p.stderr.strip().splitlines() or [''])[-1][:200]}"
    print(f"uw cat: wall {wall:.1f} s  {done[-1] if done else row.get('failed')}", flush=True)
    return row


def chart(doc: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = doc["rows"]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    comp = [r for r in rows if r["part"] == "components" and "hlo_lines" in r]
    ax = axes[0]
    sizes = sorted({r["size"] for r in comp})
    names = list(dict.fromkeys(r["component"] for r in comp))
    for i, s in enumerate(sizes):
        vals = {r["component"]: r["compile_s"] for r in comp if r["size"] == s}
        ax.barh([j + 0.4 * i for j in range(len(names))], [vals.get(n, 0) for n in names], height=0.4, label=f"{s}²")
    ax.set_yticks([j + 0.2 for j in range(len(names))], names, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("XLA compile (s), each component alone")
    ax.set_title("where the compile goes (demo problem)")
    ax.legend()
    ax = axes[1]
    fits = [r for r in rows if r["part"] == "fits" and r.get("compile_s") is not None]
    for label in dict.fromkeys(r["label"] for r in fits):
        for state, style in (("cold", "-o"), ("warm", "--x")):
            pts = sorted((r["size"], r["compile_s"]) for r in fits if r["label"] == label and r["cache"] == state)
            if pts:
                ax.plot(*zip(*pts), style, label=f"{label} ({state})")
    for r in rows:
        if r["part"] == "bucket" and r.get("compile_s") is not None:
            ax.plot([r["size"]], [max(r["compile_s"], 1e-2)], "k*", ms=10)
            ax.annotate(r["label"], (r["size"], max(r["compile_s"], 1e-2)), fontsize=7)
    ax.set_xlabel("image size (pixels per side)")
    ax.set_ylabel("compile of the whole fit (s)")
    ax.set_yscale("log")
    ax.set_title("fit_scene compile, empty cache (cold) and reused (warm)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", nargs="*", choices=("components", "fits", "demo_cli", "bucket", "uw"))
    ap.add_argument("--sizes", nargs="*", type=int)
    ap.add_argument("--configs", nargs="*", choices=tuple(CONFIGS))
    ap.add_argument("--timeout", type=float, default=900.0)
    ap.add_argument("--out", type=Path, default=common.RESULTS / "compile.json")
    ap.add_argument("--child-components", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--child-fit", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child_components:
        print(json.dumps({"rows": components_child(a.child_components)}))
        return 0
    if a.child_fit:
        print(json.dumps(common._clean(fit_child(json.loads(a.child_fit)))))
        return 0
    parts = a.only or (
        ("components", "fits", "demo_cli", "bucket") if a.quick else ("components", "fits", "demo_cli", "bucket", "uw")
    )
    res = common.Results("compile", "quick" if a.quick else "full", path=a.out)
    if "components" in parts:
        for size in (64,) if a.quick else (64, 128):
            env = dict(os.environ)
            env.pop("JAX_COMPILATION_CACHE_DIR", None)
            doc, wall, err = _run([sys.executable, __file__, "--child-components", str(size)], env, a.timeout)
            for row in doc["rows"] if doc else [{"part": "components", "size": size, "failed": err}]:
                res.add(row)
    if "demo_cli" in parts:
        res.add(demo_row(a.timeout))
    if "bucket" in parts:
        for row in bucket_rows(a.timeout):
            res.add(row)
    if "fits" in parts:
        sizes = a.sizes or ((64, 128) if a.quick else (32, 64, 128, 256))
        for label in a.configs or (QUICK_CONFIGS if a.quick else tuple(CONFIGS)):
            model, fit, loss = CONFIGS[label]
            for row in fit_rows(label, model, fit, loss, sizes, a.timeout):
                res.add(row)
    if "uw" in parts:
        row = uw_row(a.timeout)
        if row:
            res.add(row)
    res.save()
    chart(res.doc, a.out.with_suffix(".png"))
    print(f"wrote {a.out} and {a.out.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
