"""The stages of one pyramid level for several captures at once, and for one capture laid out
over several devices.

A batch: the members' problems (one structure: shape, model, stage schedule) are stacked
and each stage is one ``vmap`` of :func:`sfs_jax.solvers.solve_least_squares`, compiled once for
the batch (:func:`compiled_member_solve`).  The while loop of a vmapped solve runs until every
member has stopped; a member that has stopped is carried unchanged (per-member stopping), so
each member's result is its own fit's.  Members whose schedule parts (graduated non-convexity
chosen for some only) run that stage in separate groups.

One capture over devices (``fit.devices``): the same stages, each solve compiled with its grid
arrays constrained to a row sharding (:mod:`sfs_jax.fitting.sharding`).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..config import Config, StageConfig
from ..energy import Problem, to_physical
from ..scene import Scene
from ..solvers import compile_cached, program_key, solve_least_squares
from .problem import build_problem, check_free, free_names, image_scale
from .sharding import constrain_rows
from .stages import (
    MAX_SHARED,
    StageReport,
    energy_and_outliers,
    gnc_stages,
    is_pixel_field,
    log_gnc,
    make_optx_solver,
    outlier_threshold,
    result_name,
    run_stage,
    with_stage_loss,
)

__all__ = [
    "BATCHED_SOLVERS",
    "clear_member_compiled",
    "compiled_member_solve",
    "fit_level_batch",
    "fit_level_sharded",
    "num_member_compiled",
    "stack_trees",
    "structure_key",
    "unstack_tree",
]

#: the solvers whose solve is a pure JAX function (vmapped for a batch, sharded over devices);
#: jaxopt_lm and scipy_trf run one capture at a time on one device
BATCHED_SOLVERS = ("lm", "lm_generic", "gauss_newton", "dogleg")

#: compiled batched / sharded solves of this process, by structure (as the solvers' cache)
_MEMBER_COMPILED: dict = {}


class NotStackable(ValueError):
    """Trees that do not share one structure (pytree, array shapes and dtypes)."""


# --------------------------------------------------------------------------- trees


def structure_key(tree) -> tuple:
    """What two trees must share to be stacked: the pytree structure and each array's shape
    and dtype (Python scalars by type only: a crop's principal point differs per capture)."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    sig = tuple(
        ("array", tuple(np.shape(x)), str(x.dtype)) if eqx.is_array(x) else ("py", type(x).__name__) for x in leaves
    )
    return treedef, sig


def stack_trees(trees: list, dtype) -> object:
    """One tree of ``trees`` stacked along a new axis 0: arrays stacked, Python scalars kept when
    every tree has the same one, else stacked as an array (floats in ``dtype``)."""
    flat = [jax.tree_util.tree_flatten(t) for t in trees]
    treedef = flat[0][1]
    if any(td != treedef for _, td in flat):
        raise NotStackable("the captures' problems differ in structure")
    out = []
    for leaves in zip(*(f[0] for f in flat)):
        if all(eqx.is_array(x) for x in leaves):
            if len({(np.shape(x), str(x.dtype)) for x in leaves}) > 1:
                raise NotStackable("the captures' arrays differ in shape or dtype")
            out.append(jnp.stack([jnp.asarray(x) for x in leaves]))
        elif any(eqx.is_array(x) for x in leaves):
            raise NotStackable("a leaf is an array in some captures and a number in others")
        elif all(x == leaves[0] for x in leaves):
            out.append(leaves[0])
        else:
            a = np.asarray(leaves)
            out.append(jnp.asarray(a.astype(dtype) if np.issubdtype(a.dtype, np.floating) else a))
    return jax.tree_util.tree_unflatten(treedef, out)


def unstack_tree(tree, n: int) -> list:
    """Member i of a stacked tree, for i < ``n`` (array leaves indexed, the others kept)."""
    return [jax.tree.map(lambda x: x[i] if eqx.is_array(x) else x, tree) for i in range(n)]


# --------------------------------------------------------------------------- solves


def _batch_solve(solver, free0, problem, max_steps):
    return eqx.filter_vmap(lambda y, p: solve_least_squares(solver, y, p, max_steps))(free0, problem)


def _sharded_solve(solver, free0, problem, max_steps, mesh, grid):
    free0, problem = constrain_rows((free0, problem), mesh, grid)
    value, steps, res = solve_least_squares(solver, free0, problem, max_steps)
    return constrain_rows(value, mesh, grid), steps, res


_batch_jit = eqx.filter_jit(_batch_solve)
_sharded_jit = eqx.filter_jit(_sharded_solve)


def compiled_member_solve(solver, free0, problem, max_steps: int, mesh=None, announce: Callable | None = None):
    """The compiled solve of a stacked batch (``mesh`` None) or of one capture laid out over
    ``mesh``, from this module's cache when one of this structure was compiled before.  Call
    it as ``compiled(solver, free0, problem, max_steps)``."""
    if mesh is None:
        args, fn = (solver, free0, problem, max_steps), _batch_jit
    else:
        grid = tuple(problem.mask.shape)
        args, fn = (solver, free0, problem, max_steps, mesh, grid), _sharded_jit
    key = program_key(args[:4])
    key = None if key is None else (key, "batch" if mesh is None else (tuple(mesh.devices.shape), args[5]))
    compiled = compile_cached(_MEMBER_COMPILED, key, fn, args, announce)
    return compiled if mesh is None else (lambda *a: compiled(*a, mesh, grid))


def num_member_compiled() -> int:
    """How many batched or sharded solves this module's cache holds."""
    return len(_MEMBER_COMPILED)


def clear_member_compiled() -> None:
    """Forget this module's compiled solves."""
    _MEMBER_COMPILED.clear()


# --------------------------------------------------------------------------- stages


def _one_at_a_time(stage, raws, problems, cfg, scales, log, why: str | None):
    if log and why:
        log(f"  stage {stage.name}: one capture at a time ({why})")
    out = [run_stage(stage, r, p, cfg, s, log=log) for r, p, s in zip(raws, problems, scales)]
    return [o[0] for o in out], [o[1] for o in out]


def _batch_reason(stage: StageConfig, raw: dict, problem: Problem, cfg: Config) -> str | None:
    """Why ``stage`` cannot run as one vmapped solve (None: it can)."""
    kind = stage.solver or cfg.fit.solver
    if kind not in BATCHED_SOLVERS:
        return f"solver {kind} is not a JAX loop"
    pix = [n for n in stage.free if is_pixel_field(n, problem)]
    glob = [n for n in stage.free if not is_pixel_field(n, problem)]
    if kind == "lm" and pix and glob and sum(int(np.size(raw[n])) for n in glob) > MAX_SHARED:
        return f"more than {MAX_SHARED} shared scalars: the stage alternates"
    return None


def run_stage_members(
    stage: StageConfig,
    raws: list,
    problems: list,
    cfg: Config,
    scales: list,
    log: Callable | None = None,
    mesh=None,
) -> tuple[list, list]:
    """One stage for each member (``raws``, base ``problems``, image ``scales``): one vmapped
    solve for the batch, or (one member, ``mesh``) one solve laid out over the devices.
    Returns each member's raw variables and :class:`StageReport`."""
    names = tuple(stage.free)
    why = _batch_reason(stage, raws[0], problems[0], cfg)
    if why is not None or (len(raws) == 1 and mesh is None):
        return _one_at_a_time(stage, raws, problems, cfg, scales, log, why)
    probs = [
        eqx.tree_at(lambda p: p.init_raw, with_stage_loss(bp, stage, cfg, sc), dict(r))
        for bp, sc, r in zip(problems, scales, raws)
    ]
    kind = stage.solver or cfg.fit.solver
    max_steps = stage.max_steps or cfg.fit.max_steps
    solver = make_optx_solver(kind, names, probs[0], cfg, None)
    dtype = probs[0].images.dtype
    free0 = [{n: r[n] for n in names} for r in raws]
    if mesh is None:
        free0, problem = stack_trees(free0, dtype), stack_trees(probs, dtype)
    else:
        free0, problem = free0[0], probs[0]
    h, w = probs[0].mask.shape
    where = f"batch of {len(raws)}" if mesh is None else f"{mesh.devices.size} devices"
    announce = lambda: log and log(f"  compiling stage {stage.name} ({kind}, {h}x{w}, {where})")  # noqa: E731
    t0 = time.perf_counter()
    compiled = compiled_member_solve(solver, free0, problem, max_steps, mesh, announce)
    comp_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    value, steps, res = jax.block_until_ready(compiled(solver, free0, problem, max_steps))
    dt = time.perf_counter() - t1
    n = len(raws)
    values = unstack_tree(value, n) if mesh is None else [value]
    steps = np.atleast_1d(np.asarray(steps))
    results = unstack_tree(res, n) if mesh is None else [res]
    out_raws, reports = [], []
    for i in range(n):
        raw = {**raws[i], **values[i]}
        prob = eqx.tree_at(lambda p: p.init_raw, probs[i], dict(raw))
        threshold = outlier_threshold(cfg.loss.eta, cfg, scales[i])
        cost, outliers = energy_and_outliers({k: raw[k] for k in names}, prob, threshold)
        rep = StageReport(
            stage.name,
            list(names),
            kind,
            int(steps[i]),
            result_name(results[i]),
            float(cost),
            dt,
            comp_s,
            float(outliers),
        )
        out_raws.append(raw)
        reports.append(rep)
    if log:
        costs = ", ".join(f"{r.cost:.4e}" for r in reports)
        log(
            f"  stage {stage.name:<10} solver {kind:<11} {where}: steps {', '.join(str(r.steps) for r in reports)}"
            f"  cost {costs}  fit {dt:7.2f} s  compile {comp_s:6.2f} s"
        )
    return out_raws, reports


def _schedule_key(run: list) -> tuple:
    return tuple((s.name, s.eta, s.gnc, s.loss) for s in run)


def fit_level_batch(
    scenes: list[Scene],
    cfg: Config,
    templates: list,
    stage_cfgs,
    log: Callable | None,
    tag: str = "",
    mesh=None,
) -> tuple[list, list]:
    """Every stage of one level for each member (``scenes`` of one shape, their ``templates``):
    the members' fitted parameters and stage reports, as :func:`sfs_jax.fitting.stages.fit_level`
    gives each alone.  Members whose graduated non-convexity differs run that stage in groups."""
    names = free_names(stage_cfgs)
    problems = []
    for sc, tp in zip(scenes, templates):
        check_free(names, tp)
        problems.append(build_problem(sc, cfg, tp, names))
    raws = [dict(p.init_raw) for p in problems]
    scales = [image_scale(sc) for sc in scenes]
    reports: list[list] = [[] for _ in scenes]
    for st in stage_cfgs:
        if tag:
            st = st.model_copy(update={"name": f"{st.name}{tag}"})
        runs = [
            gnc_stages(st, raws[i], problems[i], cfg, scales[i], reports[i][-1] if reports[i] else None)
            for i in range(len(scenes))
        ]
        groups: dict = {}
        for i, (run, frac) in enumerate(runs):
            groups.setdefault(_schedule_key(run), []).append(i)
        if len(groups) > 1 and log:
            log(f"  stage {st.name}: the captures' schedules differ (graduated non-convexity): {len(groups)} groups")
        for idx in groups.values():
            run, frac = runs[idx[0]]
            log_gnc(st.name, run, frac, log)
            for s in run:
                new, reps = run_stage_members(
                    s, [raws[i] for i in idx], [problems[i] for i in idx], cfg, [scales[i] for i in idx], log, mesh
                )
                for i, r, rep in zip(idx, new, reps):
                    raws[i] = r
                    reports[i].append(rep)
    return [to_physical(r, p) for r, p in zip(raws, problems)], reports


def fit_level_sharded(scene: Scene, cfg: Config, template, stage_cfgs, log, mesh, tag: str = ""):
    """Every stage of one level of one capture, each solve laid out by image rows over
    ``mesh``: the fitted parameters and the stage reports (as :func:`fit_level`)."""
    params, reports = fit_level_batch([scene], cfg, [template], stage_cfgs, log, tag, mesh)
    return params[0], reports[0]
