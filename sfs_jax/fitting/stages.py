"""Stages of a fit: the generated schedule (L2 warm start, robust loss, graduated
non-convexity), each stage's loss weights, the choice of solver backend for a stage (the
backends and their compile cache live in :mod:`sfs_jax.solvers`), and one level's run of every
stage (:func:`fit_level`)."""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from ..config import Config, DepthPriorConfig, StageConfig
from ..energy import (
    PIXEL_FIELDS,
    LossWeights,
    Problem,
    residuals,
    to_physical,
)
from ..model.render import SceneParams
from ..progress import with_progress
from ..scene import Scene
from ..solvers import (
    PixelLayout,
    StepPrinter,
    StructuredLevenbergMarquardt,
    clear_compiled,
    compiled_solve,
    jaxopt_least_squares,
    scipy_least_squares,
    solve_least_squares,
)
from .problem import build_problem, check_free, free_names, image_scale

notices = logging.getLogger("sfs_jax")

__all__ = [
    "FitError",
    "GNC_ETA_FACTORS",
    "MAX_SHARED",
    "StageReport",
    "check_finite_stages",
    "clear_compiled",
    "default_stages",
    "energy_and_outliers",
    "fit_level",
    "gnc_stages",
    "run_stage",
    "solve_least_squares",
    "termination",
    "with_stage_loss",
]


class FitError(RuntimeError):
    """A fit that cannot give a result: its energy is not finite after a stage."""


def check_finite_stages(reports) -> None:
    """Raise :class:`FitError` naming the first stage whose final energy is not finite.  LM
    rejects every step whose cost is not finite, so such a stage started from a point with
    non-finite residuals and returns that point unchanged: no output of it can be trusted."""
    for r in reports:
        if not np.isfinite(r.cost):
            raise FitError(
                f"stage {r.name!r}: the energy is {r.cost} after {r.steps} steps, so its start already had non-finite "
                "residuals and every step was rejected; check the images and lights for NaN or inf values, a given "
                "start (depth <= 0, NaN albedo), or start from a plane (fit.init: plane, fit.init_depth: DISTANCE)"
            )


def default_stages(cfg: Config) -> list[StageConfig]:
    """An L2 warm start, then the robust loss (a cold Geman–McClure start stalls), each over
    the variables the model has: depth, albedo and, for a specular model, specular strength
    and shininess.

    ``loss.anneal_eta`` gives one robust stage per η.  ``loss.anneal_lambda`` (λ_albedo large
    to small, graduated) gives one stage per λ: with the L2 data loss, L2 stages ``l2_0``,
    ``l2_1``, …; with Geman–McClure, the L2 warm start at the first (largest) λ and then one
    robust stage per λ, paired with ``anneal_eta`` element by element when both are given (the
    config checks they have one length).  A specular prior (``loss.lambda_specular`` > 0) is
    annealed by the same factors λ_i/λ_0 from ``loss.lambda_specular``."""
    free = ["depth", "albedo"]
    if cfg.model.reflectance in ("blinn_phong", "phong"):
        free += ["specular", "shininess"]
    lams = cfg.loss.anneal_lambda

    def lam_kw(lam):
        if lam is None:
            return {}
        kw = {"lambda_albedo": float(lam)}
        if cfg.loss.lambda_specular > 0:
            kw["lambda_specular"] = float(cfg.loss.lambda_specular * lam / lams[0])
        return kw

    if cfg.loss.data == "l2" and lams:
        many = len(lams) > 1
        return [
            StageConfig(name=f"l2_{i}" if many else "l2", free=free, loss="l2", **lam_kw(lam))
            for i, lam in enumerate(lams)
        ]
    stages = [StageConfig(name="l2", free=free, loss="l2", **lam_kw(lams[0] if lams else None))]
    if cfg.loss.data == "geman_mcclure":
        etas = cfg.loss.anneal_eta or [cfg.loss.eta] * (len(lams) if lams else 1)
        many = len(etas) > 1
        gnc = cfg.loss.gnc if not (cfg.loss.anneal_eta or many) else "off"
        for i, (eta, lam) in enumerate(zip(etas, lams or [None] * len(etas))):
            stages.append(
                StageConfig(
                    name=f"robust{i if many else ''}", free=free, loss="geman_mcclure", eta=eta, gnc=gnc, **lam_kw(lam)
                )
            )
    return stages


#: graduated non-convexity (a stage's ``gnc``): the robust stage is preceded by stages at these
#: multiples of its η …
GNC_ETA_FACTORS = (8.0, 3.0)
#: … with ``gnc: auto``, when more than this fraction of the residuals exceed GNC_OUTLIER_ETAS·η
GNC_OUTLIER_FRACTION = 0.01
GNC_OUTLIER_ETAS = 3.0


@eqx.filter_jit
def energy_and_outliers(free: dict, problem: Problem, threshold):
    """(E, the fraction of the observations (weight > 0) whose image residual |Î − I| exceeds
    ``threshold``) at ``free``: one program for a stage's final cost and the outlier check of
    graduated non-convexity.  The data residual is √w·ρ(Î − I) with ρ increasing, so
    |Î − I| > t exactly where |r| > √w·ρ(t)."""
    res = residuals(free, problem)
    r = res[0]
    w = problem.weights if r.ndim == 3 else problem.weights[..., None] * jnp.ones(r.shape[-1:], r.dtype)
    t = problem.loss.data_residual(jnp.asarray(threshold, r.dtype))
    big = (jnp.abs(r) > t * jnp.sqrt(w)) & (w > 0)
    return sum(jnp.sum(x * x) for x in res), jnp.sum(big) / jnp.maximum(jnp.sum(w > 0), 1)


def outlier_threshold(eta: float, cfg: Config, scale: float) -> float:
    """The image residual above which an observation counts as an outlier of η (GNC's check)."""
    return GNC_OUTLIER_ETAS * eta * (scale if cfg.loss.relative_eta else 1.0)


def log_gnc(stage_name: str, run: list, frac: float | None, log: Callable | None) -> None:
    """Say, through ``log``, why ``run`` (:func:`gnc_stages`) anneals η, when it does."""
    if len(run) > 1 and log:
        why = "gnc: on" if frac is None else f"{100 * frac:.1f} % of the residuals exceed {GNC_OUTLIER_ETAS:g}η"
        log(f"  stage {stage_name}: {why}: η annealed from " + ", ".join(f"{f:g}η" for f in GNC_ETA_FACTORS))


def gnc_stages(
    stage: StageConfig, raw: dict, problem: Problem, cfg: Config, scale: float, previous: StageReport | None = None
) -> tuple[list, float | None]:
    """The stages that run for ``stage``: itself, preceded by its graduated non-convexity
    stages at η·:data:`GNC_ETA_FACTORS` when ``stage.gnc`` is "on", or "auto" and more than
    :data:`GNC_OUTLIER_FRACTION` of the residuals at ``raw`` exceed :data:`GNC_OUTLIER_ETAS`·η
    (the ``previous`` stage's own count when it measured at this η, as run_stage does at the
    configured one).  Returns (stages, the outlier fraction or None when not measured).

    Measured on the 64² heightfield lit from 50° (39 % of the pixels in a cast shadow in some
    image, 1 % noise): the L2 warm start ends at 10.9°; Geman–McClure from it at η alone
    9.7°, annealed from 8η 1.3°; on shadow-free scenes the check finds no outliers (no cost)."""
    if stage.loss != "geman_mcclure" or stage.gnc == "off":
        return [stage], None
    eta = stage.eta or cfg.loss.eta
    frac = None
    if stage.gnc == "auto":
        if previous is not None and previous.outliers is not None and eta == cfg.loss.eta:
            frac = previous.outliers
        else:
            prob = eqx.tree_at(lambda p: p.init_raw, problem, raw)
            frac = float(
                energy_and_outliers({n: raw[n] for n in stage.free}, prob, outlier_threshold(eta, cfg, scale))[1]
            )
        if frac <= GNC_OUTLIER_FRACTION:
            return [stage], frac
    pre = [
        stage.model_copy(update={"name": f"{stage.name}_gnc{i}", "eta": eta * f, "gnc": "off"})
        for i, f in enumerate(GNC_ETA_FACTORS)
    ]
    return pre + [stage], frac


def with_stage_loss(problem: Problem, stage: StageConfig, cfg: Config, scale: float) -> Problem:
    """``problem`` with ``stage``'s loss weights, in the problem's dtype (float64 weights would
    promote a float32 fit's residuals when x64 is on)."""
    lw = _loss_weights(stage, cfg, scale, problem.images.dtype, problem.images.shape[0])
    return eqx.tree_at(lambda p: p.loss, problem, lw)


def _loss_weights(stage: StageConfig, cfg: Config, scale: float, dtype, num_images: int) -> LossWeights:
    lc = cfg.loss
    rel = scale if lc.relative_eta else 1.0
    eta = None
    if stage.loss == "geman_mcclure":
        eta = (stage.eta or lc.eta) * rel
    lam_a = lc.lambda_albedo if stage.lambda_albedo is None else stage.lambda_albedo
    lam_s = lc.lambda_specular if stage.lambda_specular is None else stage.lambda_specular
    prior_w = cfg.depth_prior.weight if cfg.depth_prior is not None else DepthPriorConfig.model_fields["weight"].default
    return LossWeights(
        eta=eta,
        lambda_albedo=lam_a,
        eta_albedo=lc.eta_albedo,
        lambda_specular=lam_s,
        eta_specular=lc.eta_specular,
        lambda_depth=lc.lambda_depth,
        depth_prior_weight=prior_w,
        # an excess of a factor e costs what K images of residual scale (the median
        # intensity) cost a pixel: more than a bounded robust data term can pay
        albedo_bound_weight=0.0 if lc.albedo_bound is None else scale * num_images**0.5,
        dtype=dtype,
    )


# --------------------------------------------------------------------------- solving


@dataclasses.dataclass
class StageReport:
    name: str
    free: list
    solver: str
    steps: int
    result: str
    cost: float
    seconds: float
    compile_seconds: float
    #: the fraction of the observations whose image residual exceeds 3 η (the configured η) at
    #: the stage's end: the outlier check of graduated non-convexity (``loss.gnc``)
    outliers: float | None = None


def result_name(res) -> str:
    for name in ("successful", "max_steps_reached", "nonlinear_divergence", "nonlinear_max_steps_reached"):
        if hasattr(optx.RESULTS, name) and bool(res == getattr(optx.RESULTS, name)):
            return name
    return str(res)


def is_pixel_field(name: str, problem) -> bool:
    """Whether a variable lives on the pixel grid: a global specular strength and a uniform
    albedo are one value."""
    if name == "albedo":
        return problem.albedo_per_pixel
    return name in PIXEL_FIELDS and (name != "specular" or problem.specular_per_pixel)


def make_optx_solver(kind, names, problem, cfg: Config, verbose):
    f = cfg.fit
    if kind == "lm":
        pix = tuple(n for n in PIXEL_FIELDS if n in names and is_pixel_field(n, problem))
        ch = 1
        if "albedo" in pix:
            a = problem.template.material.albedo
            ch = a.shape[-1] if a.ndim == 3 else 1
        return StructuredLevenbergMarquardt(
            PixelLayout(pix, ch),
            rtol=f.rtol,
            atol=f.atol,
            ftol=f.ftol,
            lambda0=f.lambda0,
            cg_steps=f.cg_steps,
            cg_rtol=f.cg_rtol,
            multigrid=f.multigrid,
            verbose=verbose,
        )
    cg = lx.Normal(lx.CG(rtol=0.0, atol=0.0, max_steps=max(f.cg_steps, 50)))
    kw = dict(rtol=f.rtol, atol=f.atol, norm=optx.rms_norm, linear_solver=cg)
    if verbose is not None:
        kw["verbose"] = verbose
    if kind in ("lm_generic", "lm_globals"):
        if kind == "lm_globals":
            kw["linear_solver"] = lx.Normal(lx.Cholesky())
        return optx.LevenbergMarquardt(**kw)
    if kind == "gauss_newton":
        return optx.GaussNewton(**kw)
    if kind == "dogleg":
        return optx.Dogleg(**kw)
    raise ValueError(kind)


def _solve_jaxopt(free0, problem, cfg: Config, max_steps):
    return jaxopt_least_squares(free0, problem, max_steps, cfg.fit.rtol, cfg.fit.atol)


def _solve_scipy(free0, problem, cfg: Config, max_steps):
    """scipy least_squares TRF with the exact sparse Jacobian (JAX forward mode + colouring)."""
    return scipy_least_squares(free0, problem, max_steps, cfg.fit.rtol)


def _run_solver(kind, free0, problem, cfg, max_steps, verbose, name=""):
    t0 = time.perf_counter()
    if kind in ("jaxopt_lm", "scipy_trf"):
        fn = _solve_jaxopt if kind == "jaxopt_lm" else _solve_scipy
        value, steps, res = fn(free0, problem, cfg, max_steps)
        dt = time.perf_counter() - t0
        return value, steps, res, dt, 0.0
    solver = make_optx_solver(kind, free0.keys(), problem, cfg, verbose)
    h, w = problem.mask.shape
    # through the package logger, not ``log``: the working-distance trials run silent stages,
    # and their compile is the first (sfs-jax prints the logger's info lines)
    announce = lambda: notices.info(  # noqa: E731
        f"  compiling stage {name} ({kind}, {h}x{w}; the first run for this shape compiles, later ones reuse the cache)"
    )
    compiled = with_progress(
        lambda: compiled_solve(solver, free0, problem, max_steps, announce), f"compiling stage {name}"
    )
    compile_s = time.perf_counter() - t0
    t2 = time.perf_counter()
    value, steps, res = with_progress(
        lambda: jax.block_until_ready(compiled(solver, free0, problem, max_steps)),
        f"stage {name} running (at most {max_steps} LM steps)",
    )
    dt = time.perf_counter() - t2
    return value, int(steps), result_name(res), dt, compile_s


#: the most scalars shared by all pixels (lights, global material, gains) that the structured
#: LM step takes jointly with the pixel fields (one more batched CG solve per scalar, then a
#: dense Schur complement); beyond it a stage alternates
MAX_SHARED = 64


def run_stage(
    stage: StageConfig,
    raw: dict,
    base_problem: Problem,
    cfg: Config,
    scale: float,
    log: Callable | None = None,
    verbose: bool = False,
) -> tuple[dict, StageReport]:
    """One stage: the variables in ``stage.free`` are solved, the others held at ``raw``."""
    names = tuple(stage.free)
    problem = with_stage_loss(base_problem, stage, cfg, scale)
    problem = eqx.tree_at(lambda p: p.init_raw, problem, dict(raw))
    kind = stage.solver or cfg.fit.solver
    max_steps = stage.max_steps or cfg.fit.max_steps
    pix = [n for n in names if is_pixel_field(n, problem)]
    glob = [n for n in names if not is_pixel_field(n, problem)]
    vb = StepPrinter(stage.name) if verbose else None
    groups = [names]
    shared = sum(int(np.size(raw[n])) for n in glob)
    if kind == "lm" and pix and glob and shared > MAX_SHARED:
        # too many shared scalars for the structured step's dense block: alternation (shape /
        # reflectance | globals), then a joint polish on the generic path
        groups = [tuple(pix), tuple(glob)]
    steps, total_t, comp_t, res = 0, 0.0, 0.0, "successful"
    rounds = stage.rounds if len(groups) > 1 else 1
    passes = [g for _ in range(rounds) for g in groups]
    if len(groups) > 1:
        passes.append(None)  # the joint pass
    for g in passes:
        if g is None:  # the joint pass of an alternation, on the generic path
            gkind, g = "lm_generic", names
        else:
            gkind = "lm_globals" if (kind == "lm" and not any(is_pixel_field(n, problem) for n in g)) else kind
        problem = eqx.tree_at(lambda p: p.init_raw, problem, dict(raw))
        value, s, res, dt, ct = _run_solver(gkind, {n: raw[n] for n in g}, problem, cfg, max_steps, vb, stage.name)
        raw = {**raw, **value}
        steps, total_t, comp_t = steps + s, total_t + dt, comp_t + ct
    problem = eqx.tree_at(lambda p: p.init_raw, problem, dict(raw))
    cost, outliers = energy_and_outliers(
        {n: raw[n] for n in names}, problem, outlier_threshold(cfg.loss.eta, cfg, scale)
    )
    rep = StageReport(stage.name, list(names), kind, steps, res, float(cost), total_t, comp_t, float(outliers))
    if log:
        log(
            f"  stage {stage.name:<10} solver {kind:<11} steps {steps:4d}  cost {cost:.4e}  "
            f"fit {total_t:7.2f} s  compile {comp_t:6.2f} s  ({res})"
        )
    return raw, rep


def termination(stages) -> dict:
    """The fit's termination: the worst of its stages'.  ``converged`` is true when every stage
    met its tolerances (optimistix's ``successful``); otherwise ``result`` is the first other
    result and ``stages`` names the stages that ended so."""
    if not stages:
        return {"converged": True, "result": "baseline (no solver stages)", "stages": []}
    bad = [s for s in stages if s.result != "successful"]
    return {"converged": not bad, "result": bad[0].result if bad else "successful", "stages": [s.name for s in bad]}


def fit_level(scene: Scene, cfg: Config, template: SceneParams, stage_cfgs, log, verbose, tag: str = ""):
    """Every stage on one scene from ``template``: the fitted parameters and stage reports."""
    names = free_names(stage_cfgs)
    check_free(names, template)
    problem = build_problem(scene, cfg, template, names)
    raw = dict(problem.init_raw)
    scale = image_scale(scene)
    reports = []
    for st in stage_cfgs:
        if tag:
            st = st.model_copy(update={"name": f"{st.name}{tag}"})
        run, frac = gnc_stages(st, raw, problem, cfg, scale, reports[-1] if reports else None)
        log_gnc(st.name, run, frac, log)
        for s in run:
            raw, rep = run_stage(s, raw, problem, cfg, scale, log=log, verbose=verbose)
            reports.append(rep)
    return to_physical(raw, problem), reports
