"""The ladder's state: every rung (candidate model) tried, what it scored, and which was kept.
:class:`Ladder` fits a rung in full, probes it, scores it (training cost, held-out error,
BIC) and decides whether a richer rung pays; the helpers name models and build their configs."""

from __future__ import annotations

import dataclasses
import time

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ...config import Config, StageConfig
from ...energy import energy_jit
from ...model.render import SceneParams
from ...scene import Scene
from ..driver import fit_inputs
from ..problem import build_problem, image_scale, valid_weights
from ..pyramid import crop_params, uncrop_params
from ..stages import FitError, default_stages, with_stage_loss
from .probes import (
    PROBE_STEPS,
    RUNG_VARIABLES,
    SHAPE_PROBES,
    count_parameters,
    held_out_error,
    held_out_images,
    probe_params,
    project_albedo_jit,
    solve_projected,
    with_albedo,
    without_images,
)

__all__ = ["Ladder", "Rung", "config_for", "ladder_table", "model_name", "rung_globals", "rung_line", "rung_stages"]


@dataclasses.dataclass
class Rung:
    """One candidate model of the ladder and what it scored."""

    name: str
    model: dict
    parameters: int
    train_cost: float | None
    held_out_error: float | None
    bic: float | None
    seconds: float
    kept: bool
    note: str = ""


class Ladder:
    """The state of one climb: the training scene, the kept fit and every rung's score."""

    def __init__(self, whole: Scene, scene: Scene, box, cfg: Config, log):

        self.whole, self.box = whole, box  # the uncropped scene (fit_inputs crops it again)
        self.last_result = self.last_cfg = None
        self.cfg, self.log = cfg, log
        self.held = held_out_images(scene.num_images, cfg.model.held_out_every)
        self.scene = scene
        self.train = without_images(scene, self.held) if self.held.any() else scene
        self.weights = valid_weights(scene, cfg)
        self.scale = image_scale(scene)
        rel = self.scale if cfg.loss.relative_eta else 1.0
        self.eta = cfg.loss.eta * rel if cfg.loss.data == "geman_mcclure" else None
        self.rungs: list[Rung] = []
        self.kept_count = 0  # fits kept so far: probes made from the kept fit are reused until it changes
        self.model: dict | None = None
        self.params: SceneParams | None = None
        self._references: dict = {}

    def _score(self, model, params, problem, free, extra_parameters: int | None = None, l2: bool = False):

        # the last stage's loss weights (or the squared residuals, ``l2``)
        last = StageConfig(name="score", free=["depth"], loss="l2" if l2 else self.cfg.loss.data)
        problem = with_stage_loss(problem, last, self.cfg, self.scale)
        cost = float(energy_jit(free, problem))
        # residuals: the observations that carry one, times the colour channels
        n = int(np.sum(np.asarray(problem.weights) > 0)) * (problem.images.shape[-1] if problem.images.ndim == 4 else 1)
        p = count_parameters(model, params, problem.mask)
        # a probe's BIC counts what it fitted: the kept model's parameters plus its shared values
        p_fit = p if extra_parameters is None else count_parameters(self.model, params, problem.mask) + extra_parameters
        bic = n * np.log(max(cost, 1e-300) / max(n, 1)) + p_fit * np.log(max(n, 2))
        eta = None if l2 else self.eta
        held = held_out_error(params, self.scene, self.weights, self.held, eta) if self.held.any() else None
        return cost, held, float(bic), p

    def fit(self, model: dict, template: SceneParams, stages, note: str = "") -> tuple[SceneParams, Rung]:
        """Fit ``model`` from ``template`` on all images (:func:`~sfs_jax.fitting.driver.fit_inputs` with these stages); keep
        the FitResult, and score the fit on the training images like a probe."""
        cfg = config_for(self.cfg, model)
        cfg = cfg.model_copy(update={"fit": cfg.fit.model_copy(update={"stages": list(stages)})})
        t0 = time.perf_counter()
        self.last_cfg = cfg
        try:
            self.last_result = fit_inputs(
                self.whole, cfg, log=self.log, init_params=uncrop_params(template, self.box, self.whole.shape)
            )
        except FitError:  # no finite energy: scored as a diverged fit, which the ladder drops
            nan = float("nan")
            return template, Rung(
                model_name(model),
                dict(model),
                count_parameters(model, template, self.train.mask),
                nan,
                nan,
                nan,
                time.perf_counter() - t0,
                False,
                note,
            )
        params = crop_params(self.last_result.params, self.box)
        names = tuple(dict.fromkeys(n for s in stages for n in s.free))
        problem = self._problem(model, params, names)
        cost, held, bic, p = self._score(model, params, problem, {n: problem.init_raw[n] for n in names})
        return params, Rung(model_name(model), dict(model), p, cost, held, bic, time.perf_counter() - t0, False, note)

    def _problem(self, model, template, names):

        cfg = config_for(self.cfg, model)
        problem = build_problem(self.train, cfg, template, tuple(dict.fromkeys(names)))
        last = StageConfig(name="probe", free=list(names) or ["depth"], loss=self.cfg.loss.data)  # (its loss weights)
        return with_stage_loss(problem, last, self.cfg, self.scale)

    def projected(self, model: dict, params: SceneParams, note: str = "", l2: bool = False) -> Rung:
        """``model`` scored at ``params`` with the albedo projected (per pixel or uniform, as the
        model has it) and nothing else fitted; ``l2``: by squared residuals (the albedo's choice:
        a robust cost saturates where a wrong shape and a texture both leave large residuals)."""
        t0 = time.perf_counter()
        problem = self._problem(model, params, ("depth",))
        a, _, _ = project_albedo_jit(params, problem)
        params = with_albedo(params, a)
        problem = eqx.tree_at(lambda p: p.template, problem, params)
        cost, held, bic, p = self._score(model, params, problem, {}, l2=l2)
        return Rung(model_name(model), dict(model), p, cost, held, bic, time.perf_counter() - t0, False, note)

    def start_choice(
        self, simple: dict, simple_params, rich: dict, rich_params, what_simple: str, what_rich: str
    ) -> bool:
        """Two albedo models at the start, each projected there and scored by squared residuals
        (:meth:`projected`): whether the richer one pays.  Both become rungs; the chosen one's
        note says so."""
        a = self.projected(simple, simple_params, l2=True, note=f"at the start: {what_simple} (L2 scores)")
        b = self.projected(rich, rich_params, l2=True, note=f"at the start: {what_rich} (L2 scores)")
        pays = self.pays(b, (a.held_out_error, a.bic))
        (b if pays else a).note += "; chosen for the first fit"
        self.rungs += [a, b]
        if self.log:
            self.log(rung_line(a) + "\n" + rung_line(b))
        return pays

    def reference(self) -> tuple:
        """The kept model's held-out error measured as a probe measures it (shape held, albedo
        projected): the (held-out error, BIC) a probe's are compared with; once per kept fit."""
        if self.kept_count not in self._references:
            r = self.projected(self.model, self.params)
            self._references[self.kept_count] = (r.held_out_error, r.bic)
        return self._references[self.kept_count]

    def probe(self, model: dict, template: SceneParams, free_names, note: str = "") -> tuple[SceneParams, Rung]:
        """Fit only ``free_names`` (the rung's new globals) with the shape held at ``template``
        and the albedo eliminated (:func:`projected_residuals`)."""
        t0 = time.perf_counter()
        names = tuple(n for n in free_names if n not in SHAPE_PROBES)
        problem = self._problem(model, template, names)
        free0 = {n: jnp.mean(problem.init_raw[n]) if n.startswith("light_") else problem.init_raw[n] for n in names}
        free0.update({n: jnp.zeros((), template.depth.dtype) for n in free_names if n in SHAPE_PROBES})
        # one or two shared values: 20 steps settle them, or show they drift to the simpler
        # model's boundary (a falloff exponent or radius shrinking to 0), which is the answer
        value, steps = solve_projected(free0, problem, min(self.cfg.fit.max_steps, PROBE_STEPS))
        params = probe_params(value, problem)
        a, _, _ = project_albedo_jit(params, problem)
        params = with_albedo(params, a)
        if self.log:
            self.log(
                f"  probe {model_name(model):<22} {', '.join(free_names)} free, shape held, albedo projected: "
                f"{int(steps)} steps"
            )
        # scored with the projected albedo in place (the template's albedo is the last fit's)
        problem = self._problem(model, params, names)
        cost, held, bic, p = self._score(
            model, params, problem, {n: problem.init_raw[n] for n in names}, extra_parameters=len(free_names)
        )
        return params, Rung(model_name(model), dict(model), p, cost, held, bic, time.perf_counter() - t0, False, note)

    def last_kept(self) -> Rung:
        return next(r for r in reversed(self.rungs) if r.kept)

    def keep(self, model, params, rung: Rung):
        self.kept_count += 1
        self.kept_result, self.kept_cfg = self.last_result, self.last_cfg
        rung.kept = True
        self.model, self.params = dict(model), params
        self.rungs.append(rung)

    def pays(self, rung: Rung, reference: tuple | None = None) -> bool:
        """A richer rung pays when it lowers the held-out error (against ``reference``, else
        the last kept rung's) by more than ``model.min_improvement`` without raising the BIC;
        with nothing held out, when it lowers the BIC by that fraction."""
        if reference is None:
            last = self.last_kept()
            reference = (last.held_out_error, last.bic)
        ref_held, ref_bic = reference
        if rung.held_out_error is not None and ref_held is not None:
            # and the BIC must not get worse: a held-out gain bought with many more parameters
            # (a specular map for a few highlights) is overfitting
            return rung.held_out_error < (1.0 - self.cfg.model.min_improvement) * ref_held and rung.bic <= ref_bic
        return rung.bic < ref_bic - abs(ref_bic) * self.cfg.model.min_improvement


def model_name(model: dict) -> str:
    refl = model["reflectance"]
    if model.get("ambient"):
        refl += "+ambient"
    if refl != "lambert" and model.get("specular") == "per_pixel":
        refl += "+specular_map"
    albedo = ", uniform albedo" if model.get("albedo") == "uniform" else ""
    if model.get("albedo_colour") == "grey":
        albedo += ", grey albedo"
    return f"{model['light']}/{refl}{albedo}"


def config_for(cfg: Config, model: dict) -> Config:
    m = cfg.model.model_copy(
        update={
            "light": "data",
            "reflectance": model["reflectance"],
            "specular": model.get("specular", "global"),
            "albedo": model.get("albedo", "per_pixel"),
            "albedo_colour": model.get("albedo_colour", "rgb"),
        }
    )
    return cfg.model_copy(update={"model": m})


def rung_stages(cfg: Config, per_pixel_specular: bool, globals_: tuple = ()) -> list[StageConfig]:
    """The configured L2 → robust schedule over the pixel fields and the kept rungs' global
    parameters (``fit_scene`` alternates them with the shape and polishes them jointly)."""

    free = ["depth", "albedo"] + (["specular"] if per_pixel_specular else [])
    free += [g for g in dict.fromkeys(globals_) if g not in free]
    base = config_for(cfg, {"light": "data", "reflectance": "lambert"})
    return [s.model_copy(update={"free": list(free)}) for s in default_stages(base)]


def rung_globals(model: dict) -> tuple:
    """The global parameters a model frees beyond the shape and albedo."""
    out = ["ambient"] if model.get("ambient") else []
    if model["light"] == "spot" or model.get("spot"):
        out += RUNG_VARIABLES["spot"]
    if model["light"] == "sphere":
        out += RUNG_VARIABLES["sphere"]
    if model["reflectance"] != "lambert":
        out += ["shininess"] if model.get("specular") == "per_pixel" else ["specular", "shininess"]
    return tuple(out)


def fmt(x) -> str:
    return "-" if x is None else f"{x:.4e}"


def rung_line(r: Rung) -> str:
    return (
        f"  ladder {r.name:<32} params {r.parameters:7d}  train cost {fmt(r.train_cost)}  "
        f"held-out {fmt(r.held_out_error)}  BIC {fmt(r.bic)}  {r.seconds:6.1f} s  "
        f"{'KEPT' if r.kept else '    '}  {r.note}"
    )


def ladder_table(ladder: list[dict]) -> str:
    """The ladder as printed by the CLI: one line per candidate."""
    return "\n".join(rung_line(Rung(**r)) for r in ladder)
