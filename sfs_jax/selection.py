"""No more model than the scene needs: ``model.light: auto`` and ``model.reflectance: auto``.

Families, simplest first (each member contains the one before it):
    lights       directional ⊂ point ⊂ spot (power falloff, axis and exponent free)
                 ⊂ sphere (radius free; with the spot falloff when that was kept)
    reflectance  lambert ⊂ + ambient (one offset b for every image) ⊂ blinn_phong with one
                 global specular strength and shininess ⊂ blinn_phong with a specular map
    albedo       uniform (one value per channel) ⊂ per pixel (``model.albedo: auto``);
                 of colour images, grey (one value for every channel) ⊂ RGB
                 (``model.albedo_colour: auto``: chosen at the start like the extent, and an
                 RGB albedo probed again at the chosen fit when grey was kept)

The choice climbs the ladder.  Every full fit uses all images; every ``model.held_out_every``-th
image (from image 1) is held out of the *probes* and scored on:

1. directional against point needs no fit when the lights' positions are known: a directional
   model is kept when, over the object at its starting depth, every light's direction varies
   by less than ``model.directional_tolerance_deg`` and its irradiance factor f(l)/att(r) by
   less than 2 % (:func:`directional_deviation`);
2. the simplest model is fitted (the configured stages: L2, then the robust loss); with
   ``model.albedo: auto`` its albedo is chosen first at the least-squares start (a uniform and
   a per-pixel albedo projected onto that shape and scored like a probe, but by squared
   residuals: where a poor start and a texture both leave large residuals a robust cost
   saturates for both and cannot tell them apart), so a textured object
   is not fitted with a uniform albedo first; a uniform albedo kept is probed per pixel again
   at the fitted shape (projection alone);
3. each richer rung is first *probed*: from the last kept fit, its new parameters alone are
   fitted on the training images with the shape held and the albedo eliminated in closed form
   (variable projection, :func:`projected_residuals`; a small dense LM).  The ambient offset's
   probe frees the shape's relief scale with it (:func:`with_relief`): a ring of lights sees an
   offset much as normals flattened towards the camera, so a Lambertian fit has absorbed it
   into a flatter shape, and with the shape held no offset would pay.  A rung is kept when that
   lowers the held-out error by more than ``model.min_improvement`` (relative, against the kept
   model measured the same way) without raising the BIC; then the rung is fitted in full
   (shape, albedo and its parameters together) as a plain fit of that model would be, from the
   configured start with its new parameters at their starting values, and kept when the full
   fit pays in turn against the kept fit (the same test on full fits).
   Otherwise the climb of that family stops;
4. lights first, then reflectance (the ambient offset, then the lobe, which is tried whether
   or not the offset paid: the two are independent additions); when the lobe is kept and the lights are still point
   lights, the light rungs are probed once more from the Blinn–Phong fit (highlights a
   Lambertian fit misfits can hide what the lights need);
5. the last kept fit is the result (when nothing richer pays, auto costs the plain fit plus
   the probes).

Held-out error: the mean of the data term's per-residual cost over the held-out images
(Geman–McClure ρ(x) = x²/(η² + x²) with the fit's η, or x² for L2) — the energy the fit
minimises, evaluated on images it did not see (a probe fits one radius or falloff exponent
shared by all lights, so the held-out images' lights have it too).
BIC = n ln(E/n) + p ln n on the training residuals (n residuals, p free parameters).

The full fits solve shape and light radius (or falloff) in one structured step
(:mod:`sfs_jax.solvers.structured`, its Schur block): alternating them had left a sphere-light
fit started at a small radius along the shallow (depth scale, radius) valley.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import lights as L
from .camera import backproject
from .config import Config, StageConfig
from .energy import energy_jit, to_physical
from .light_model import light_model_name, model_lights
from .losses import robust_residual
from .problem import as_dtype, build_problem, image_scale, valid_weights
from .pyramid import crop_params, crop_to_mask, uncrop_params
from .reflectance import Material
from .render import SceneParams, as_channels, render
from .scene import Scene
from .solvers.dense import dense_levenberg_marquardt
from .stages import FitError, default_stages, with_stage_loss
from .start import initial_params

__all__ = ["Rung", "select_model", "held_out_images", "directional_deviation", "richer_lights",
           "held_out_error", "count_parameters"]

#: the light parameters each light rung frees in its full fit
RUNG_VARIABLES = {
    "spot": ("light_axis", "light_exponent"),
    "sphere": ("light_radius",),
}
#: what a probe of each rung fits: one value shared by all lights (an LED ring's lights are
#: alike; the held-out images' lights get it too), spot lights aimed at the object
PROBE_VARIABLES = {
    "spot": ("light_exponent",),
    "sphere": ("light_radius",),
    "blinn_phong": ("specular", "shininess"),
}
#: the falloff exponent a spot rung starts from (f = cos^e ≈ 1: the isotropic point light)
SPOT_EXPONENT_INIT = 0.05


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


# --------------------------------------------------------------------------- pieces


def held_out_images(num_images: int, every: int = 4) -> np.ndarray:
    """(K,) bool: the images held out while choosing — every ``every``-th from image 1 (image 0
    carries the gauge), none when there are fewer than 4 images."""
    held = np.zeros(num_images, bool)
    if num_images >= 4:
        held[1::every] = True
    return held


def _without(scene: Scene, held) -> Scene:
    """The scene with the ``held`` images carrying no residual (same shapes as the whole)."""
    valid = np.ones(scene.images.shape[:3], bool) if scene.valid is None else np.array(scene.valid, bool)
    valid[np.asarray(held, bool)] = False
    return dataclasses.replace(scene, valid=valid)


def directional_deviation(lights, camera, depth, mask, max_points: int = 4096) -> dict:
    """How far each point-like light is from a directional one over the object:
    the largest angle (degrees) between the light direction at a surface point and at the
    object's centre, and the largest relative spread max/min − 1 of the irradiance factor
    f(l)/att(r) over the surface."""
    X = np.asarray(backproject(camera, jnp.asarray(depth)))[np.asarray(mask, bool)]
    if X.shape[0] > max_points:
        X = X[np.linspace(0, X.shape[0] - 1, max_points).astype(int)]
    ang, spread = _direction_spread(lights, jnp.asarray(X))
    return {"max_angle_deg": float(ang), "max_irradiance_spread": float(spread)}


@eqx.filter_jit
def _direction_spread(lights, X):
    """(largest angle in degrees, largest irradiance spread) of :func:`directional_deviation`."""
    centre = jnp.mean(X, 0, keepdims=True)

    def one(light):
        l, e = light.specular_source(X)
        lc, _ = light.specular_source(centre)
        # atan2(|l × lc|, l · lc): accurate for small angles, where arccos loses them in float32
        ang = jnp.degrees(jnp.arctan2(jnp.linalg.norm(jnp.cross(l, lc), axis=-1), jnp.sum(l * lc, -1)))
        return jnp.max(ang), jnp.max(e) / jnp.maximum(jnp.min(e), 1e-30) - 1.0

    ang, spread = jax.vmap(one)(lights)
    return jnp.max(ang), jnp.max(spread)


def _centre(camera, depth, mask):
    X = np.asarray(backproject(camera, jnp.asarray(depth)))[np.asarray(mask, bool)]
    return jnp.asarray(X.mean(0))


def richer_lights(lights, rung: str, centre, radius_init: float = 0.1):
    """The lights of the next rung, equal (or, for the spot rung, nearly so) to ``lights``:
    ``directional`` (from point-like lights: the direction and irradiance at ``centre``),
    ``point`` (the data's positions), ``spot`` (a power falloff aimed at ``centre`` with
    exponent :data:`SPOT_EXPONENT_INIT`), ``sphere`` (radius ``radius_init``, falloff kept)."""
    dtype = lights.intensity.dtype
    if rung == "directional":
        l, e = jax.vmap(lambda li: li.specular_source(centre[None]))(lights)
        return L.DirectionalLight(l[:, 0], e[:, 0])
    if rung == "point":
        if isinstance(lights, L.SphereLight):
            return L.PointLight(lights.position, lights.intensity, lights.attenuation, lights.falloff)
        return lights
    if rung == "spot":
        axis = centre[None, :] - lights.position
        k = lights.intensity.shape[0]
        fall = L.PowerFalloff(axis, jnp.full((k,), SPOT_EXPONENT_INIT, dtype), jnp.full((k,), -1.0, dtype),
                              jnp.full((k,), 0.02, dtype))
        return eqx.tree_at(lambda li: li.falloff, lights, fall)
    if rung == "sphere":
        k = lights.intensity.shape[0]
        return L.SphereLight(lights.position, jnp.full((k,), radius_init, dtype), lights.intensity,
                             lights.attenuation, lights.falloff)
    raise ValueError(rung)


def _specular_material(mat: Material, cfg: Config, per_pixel: bool, shape) -> Material:
    spec = mat.specular if mat.lobe != "none" else jnp.asarray(cfg.model.specular_init, mat.albedo.dtype)
    shin = mat.shininess if mat.lobe != "none" else jnp.asarray(cfg.model.shininess_init, mat.albedo.dtype)
    spec = jnp.broadcast_to(jnp.mean(spec), shape) if per_pixel else jnp.mean(spec)
    return Material(mat.albedo, spec, shin, mat.ambient, mat.emission, lobe="blinn_phong")


def count_parameters(model: dict, params: SceneParams, mask) -> int:
    """Free parameters of a candidate model: depth over the mask and the albedo (× channels)
    per pixel or one value, the ambient offset, the specular map or the global specular strength and shininess, and the light parameters its
    rung frees (spot: axis and exponent, sphere: radius, per light)."""
    m = int(np.sum(np.asarray(mask)))
    a = jnp.asarray(params.material.albedo)
    channels = a.shape[-1] if a.ndim == 3 else 1
    n = m + (channels if model.get("albedo") == "uniform" else m * channels)
    k = int(params.lights.intensity.shape[0])
    if model.get("ambient"):
        n += 1
    if model["reflectance"] != "lambert":
        n += (m if model.get("specular") == "per_pixel" else 1) + 1
    if model["light"] == "spot" or model.get("spot"):  # (a declared area light's point limit fits no falloff)
        n += 4 * k
    if model["light"] == "sphere":
        n += k
    return n


def held_out_error(params: SceneParams, scene: Scene, weights, held, eta) -> float:
    """Mean data-term cost per residual over the ``held`` images (ρ_GM with ``eta``, or the
    squared residual when ``eta`` is None)."""
    pred = np.asarray(as_channels(_render(params, scene.camera, jnp.asarray(scene.mask)), scene.images), np.float64)
    r = pred - np.asarray(scene.images, np.float64)
    w = np.asarray(weights, np.float64)
    if r.ndim == 4:
        w = w[..., None] * np.ones(r.shape[-1])
    r, w = r[held], w[held]
    rho = r * r if eta is None else r * r / (eta * eta + r * r)
    return float(np.sum(w * rho) / max(np.sum(w), 1.0))


def project_albedo(params: SceneParams, problem) -> tuple:
    """The images are affine in the albedo, I ≈ a·A + B (A, B rendered with albedo 1 and 0);
    with everything else held, the least-squares albedo of each pixel (and channel) is

        a* = Σ_k w_k A_k (I_k − B_k) / Σ_k w_k A_k²

    over the images that carry a residual (weights w); a uniform albedo (the problem's
    ``albedo_per_pixel`` False) sums over the pixels too, and a grey albedo of colour images
    (``params`` with an (H, W) albedo) over the channels.  Returns (a*, A, B)."""
    mat = params.material
    at = lambda v: eqx.tree_at(lambda p: p.material.albedo, params, jnp.broadcast_to(v, jnp.shape(mat.albedo)).astype(mat.albedo.dtype))
    I = problem.images
    B = as_channels(render(at(0.0), problem.camera, problem.mask, problem.visibility), I)
    A = as_channels(render(at(1.0), problem.camera, problem.mask, problem.visibility), I) - B
    w = problem.weights if A.ndim == 3 else problem.weights[..., None]
    grey = A.ndim == 4 and jnp.ndim(mat.albedo) == 2
    axes = (0,) if problem.albedo_per_pixel else (0, 1, 2)  # a uniform albedo: summed over the pixels too
    axes += (3,) if grey else ()
    num, den = jnp.sum(w * A * (I - B), axes), jnp.sum(w * A * A, axes)
    shape = jnp.shape(mat.albedo) if grey else A.shape[1:]
    a = jnp.broadcast_to(num / jnp.maximum(den, 1e-20), shape)
    return jnp.where(jnp.broadcast_to(den, shape) > 0, jnp.clip(a, 1e-4, None), jnp.asarray(mat.albedo) * jnp.ones(shape, a.dtype)), A, B


#: most LM steps of a probe
PROBE_STEPS = 20
#: probe variables (not a model's): log s of the shape's relief scale (:func:`with_relief`) and
#: of its distance from the camera (z' = s·z)
RELIEF = "relief"
DEPTH_SCALE = "depth_scale"
SHAPE_PROBES = (RELIEF, DEPTH_SCALE)

# compiled once per shape: scoring a rung op by op cost as much as a probe's solve
_render = eqx.filter_jit(render)
_project_albedo = eqx.filter_jit(project_albedo)


def _expand_shared(free, problem) -> dict:
    """Variables given as one shared value (a scalar for a per-light (K,) variable) broadcast to
    their full shape."""
    return {n: jnp.broadcast_to(v, jnp.shape(problem.init_raw[n])) for n, v in free.items()}


def with_relief(params: SceneParams, log_scale, mask) -> SceneParams:
    """The depth's relief scaled by s = exp(``log_scale``) about its mean z̄ over the mask,
    z' = z̄ + s·(z − z̄): the shape change that flattens (s < 1) or steepens every normal
    towards the camera at once."""
    m = jnp.asarray(mask, params.depth.dtype)
    zbar = jnp.sum(params.depth * m) / jnp.maximum(jnp.sum(m), 1.0)
    return eqx.tree_at(lambda p: p.depth, params, zbar + jnp.exp(log_scale) * (params.depth - zbar))


def _reshape(params: SceneParams, shape: dict, mask) -> SceneParams:
    """``params`` with a probe's shape variables applied: the relief scale, then the distance."""
    if RELIEF in shape:
        params = with_relief(params, shape[RELIEF], mask)
    if DEPTH_SCALE in shape:
        params = eqx.tree_at(lambda p: p.depth, params, params.depth * jnp.exp(shape[DEPTH_SCALE]))
    return params


def _probe_params(free: dict, problem) -> SceneParams:
    """The scene parameters at a probe's free values: shared values broadcast, the shape
    variables (:data:`SHAPE_PROBES`) applied."""
    free = dict(free)
    shape = {n: free.pop(n) for n in SHAPE_PROBES if n in free}
    return _reshape(to_physical(_expand_shared(free, problem), problem), shape, problem.mask)


def projected_residuals(free, problem):
    """Data residuals (robust when the problem's loss is) with the albedo eliminated by
    :func:`project_albedo`: a function of the global parameters alone (variable projection).
    A scalar given for a per-light variable is shared by all lights; ``free['relief']`` (a
    probe's own variable, not a model's) scales the depth's relief (:func:`with_relief`),
    ``free['depth_scale']`` its distance from the camera."""
    params = _probe_params(free, problem)
    a, A, B = project_albedo(params, problem)
    w = problem.weights if A.ndim == 3 else problem.weights[..., None]
    a = a[..., None] if a.ndim < A.ndim - 1 else a  # a grey albedo of colour images
    r = jnp.sqrt(w) * (problem.images - (a[None] * A + B))
    return robust_residual(r, problem.loss.eta)


@eqx.filter_jit
def _solve_projected(free0, problem, max_steps: int):
    # a few shared values: a small dense LM (an optimistix solve took longer to trace and
    # lower than to run: most of a probe's time on a small image)
    return dense_levenberg_marquardt(projected_residuals, free0, problem, max_steps, rtol=1e-5, atol=1e-7)


def _with_albedo(params: SceneParams, a) -> SceneParams:
    return eqx.tree_at(lambda p: p.material.albedo, params, a.astype(params.material.albedo.dtype))


# --------------------------------------------------------------------------- the climb


class _Ladder:
    """The state of one climb: the training scene, the kept fit and every rung's score."""

    def __init__(self, whole: Scene, scene: Scene, box, cfg: Config, log):

        self.whole, self.box = whole, box  # the uncropped scene (fit_scene crops it again)
        self.last_result = None
        self.cfg, self.log = cfg, log
        self.held = held_out_images(scene.num_images, cfg.model.held_out_every)
        self.scene = scene
        self.train = _without(scene, self.held) if self.held.any() else scene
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
        """Fit ``model`` from ``template`` on all images (``fit_scene`` with these stages); keep
        the FitResult, and score the fit on the training images like a probe."""
        from .fit import fit_scene  # late: fit dispatches model: auto here

        cfg = _config_for(self.cfg, model)
        cfg = cfg.model_copy(update={"fit": cfg.fit.model_copy(update={"stages": list(stages)})})
        t0 = time.perf_counter()
        try:
            self.last_result = fit_scene(self.whole, cfg, log=self.log,
                                         init_params=uncrop_params(template, self.box, self.whole.shape))
        except FitError:  # no finite energy: scored as a diverged fit, which the ladder drops
            nan = float("nan")
            return template, Rung(_name(model), dict(model), count_parameters(model, template, self.train.mask),
                                  nan, nan, nan, time.perf_counter() - t0, False, note)
        params = crop_params(self.last_result.params, self.box)
        names = tuple(dict.fromkeys(n for s in stages for n in s.free))
        problem = self._problem(model, params, names)
        cost, held, bic, p = self._score(model, params, problem, {n: problem.init_raw[n] for n in names})
        return params, Rung(_name(model), dict(model), p, cost, held, bic, time.perf_counter() - t0, False, note)

    def _problem(self, model, template, names):

        cfg = _config_for(self.cfg, model)
        problem = build_problem(self.train, cfg, template, tuple(dict.fromkeys(names)))
        last = StageConfig(name="probe", free=list(names) or ["depth"], loss=self.cfg.loss.data)  # (its loss weights)
        return with_stage_loss(problem, last, self.cfg, self.scale)

    def projected(self, model: dict, params: SceneParams, note: str = "", l2: bool = False) -> Rung:
        """``model`` scored at ``params`` with the albedo projected (per pixel or uniform, as the
        model has it) and nothing else fitted; ``l2``: by squared residuals (the albedo's choice:
        a robust cost saturates where a wrong shape and a texture both leave large residuals)."""
        t0 = time.perf_counter()
        problem = self._problem(model, params, ("depth",))
        a, _, _ = _project_albedo(params, problem)
        params = _with_albedo(params, a)
        problem = eqx.tree_at(lambda p: p.template, problem, params)
        cost, held, bic, p = self._score(model, params, problem, {}, l2=l2)
        return Rung(_name(model), dict(model), p, cost, held, bic, time.perf_counter() - t0, False, note)

    def start_choice(self, simple: dict, simple_params, rich: dict, rich_params, what_simple: str, what_rich: str) -> bool:
        """Two albedo models at the start, each projected there and scored by squared residuals
        (:meth:`projected`): whether the richer one pays.  Both become rungs; the chosen one's
        note says so."""
        a = self.projected(simple, simple_params, l2=True, note=f"at the start: {what_simple} (L2 scores)")
        b = self.projected(rich, rich_params, l2=True, note=f"at the start: {what_rich} (L2 scores)")
        pays = self.pays(b, (a.held_out_error, a.bic))
        (b if pays else a).note += "; chosen for the first fit"
        self.rungs += [a, b]
        if self.log:
            self.log(_rung_line(a) + "\n" + _rung_line(b))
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
        free0 = {n: jnp.mean(problem.init_raw[n]) if n.startswith("light_") else problem.init_raw[n]
                 for n in names}
        free0.update({n: jnp.zeros((), template.depth.dtype) for n in free_names if n in SHAPE_PROBES})
        # one or two shared values: 20 steps settle them, or show they drift to the simpler
        # model's boundary (a falloff exponent or radius shrinking to 0), which is the answer
        value, steps = _solve_projected(free0, problem, min(self.cfg.fit.max_steps, PROBE_STEPS))
        params = _probe_params(value, problem)
        a, _, _ = _project_albedo(params, problem)
        params = _with_albedo(params, a)
        if self.log:
            self.log(f"  probe {_name(model):<22} {', '.join(free_names)} free, shape held, albedo projected: "
                     f"{int(steps)} steps")
        # scored with the projected albedo in place (the template's albedo is the last fit's)
        problem = self._problem(model, params, names)
        cost, held, bic, p = self._score(model, params, problem, {n: problem.init_raw[n] for n in names},
                                         extra_parameters=len(free_names))
        return params, Rung(_name(model), dict(model), p, cost, held, bic, time.perf_counter() - t0, False, note)

    def last_kept(self) -> Rung:
        return next(r for r in reversed(self.rungs) if r.kept)

    def keep(self, model, params, rung: Rung):
        self.kept_count += 1
        self.kept_result = self.last_result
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


def _name(model: dict) -> str:
    refl = model["reflectance"]
    if model.get("ambient"):
        refl += "+ambient"
    if refl != "lambert" and model.get("specular") == "per_pixel":
        refl += "+specular_map"
    albedo = ", uniform albedo" if model.get("albedo") == "uniform" else ""
    if model.get("albedo_colour") == "grey":
        albedo += ", grey albedo"
    return f"{model['light']}/{refl}{albedo}"


def _config_for(cfg: Config, model: dict) -> Config:
    m = cfg.model.model_copy(update={"light": "data", "reflectance": model["reflectance"],
                                     "specular": model.get("specular", "global"),
                                     "albedo": model.get("albedo", "per_pixel"),
                                     "albedo_colour": model.get("albedo_colour", "rgb")})
    return cfg.model_copy(update={"model": m})


def _stages(cfg: Config, per_pixel_specular: bool, globals_: tuple = ()) -> list[StageConfig]:
    """The configured L2 → robust schedule over the pixel fields and the kept rungs' global
    parameters (``fit_scene`` alternates them with the shape and polishes them jointly)."""

    free = ["depth", "albedo"] + (["specular"] if per_pixel_specular else [])
    free += [g for g in dict.fromkeys(globals_) if g not in free]
    base = _config_for(cfg, {"light": "data", "reflectance": "lambert"})
    return [s.model_copy(update={"free": list(free)}) for s in default_stages(base)]


def _rung_globals(model: dict) -> tuple:
    """The global parameters a model frees beyond the shape and albedo."""
    out = ["ambient"] if model.get("ambient") else []
    if model["light"] == "spot" or model.get("spot"):
        out += RUNG_VARIABLES["spot"]
    if model["light"] == "sphere":
        out += RUNG_VARIABLES["sphere"]
    if model["reflectance"] != "lambert":
        out += ["shininess"] if model.get("specular") == "per_pixel" else ["specular", "shininess"]
    return tuple(out)


def select_model(scene: Scene, cfg: Config, log: Callable | None = print):
    """Climb the model ladder on ``scene`` (see the module docstring) and fit the chosen model
    on all images; returns the :class:`~sfs_jax.fit.FitResult` with ``model['ladder']``."""

    t_start = time.perf_counter()
    sc, box = crop_to_mask(scene)
    dtype = jnp.float64 if cfg.fit.dtype == "float64" else jnp.float32
    lad = _Ladder(scene, sc, box, cfg, log)
    say = log or (lambda *_: None)
    light_auto, refl_auto = cfg.model.light == "auto", cfg.model.reflectance == "auto"
    data_lights = as_dtype(sc.lights, dtype)
    point_like = isinstance(data_lights, (L.PointLight, L.SphereLight))
    # a rig that declares flat area lights: their point limit first, the declared lights the rung
    area_declared = light_auto and isinstance(data_lights, (L.DiscLight, L.PolygonLight))

    # the start: lights from the data (or the configured model), Lambert when reflectance is auto
    if light_auto:
        lights = (richer_lights(data_lights, "point", None) if point_like else
                  L.area_point_limit(data_lights) if area_declared else data_lights)
    else:
        lights = as_dtype(model_lights(sc.lights, cfg.model.light, cfg.model.light_radius_init), dtype)
    refl0 = "lambert" if refl_auto else cfg.model.reflectance
    albedo_auto = cfg.model.albedo == "auto"
    # the ladder's spot rung frees a PowerFalloff's axis and exponent (RUNG_VARIABLES): lights
    # with a given beam profile (BeamFalloff, which has neither) climb it as point lights do
    beam = isinstance(getattr(lights, "falloff", None), L.BeamFalloff)
    model = {"light": "point" if area_declared or beam else light_model_name(lights), "reflectance": refl0,
             "specular": cfg.model.specular if refl0 != "lambert" else None,
             "albedo": "per_pixel" if albedo_auto else cfg.model.albedo, "ambient": False}
    colour = sc.images.ndim == 4
    colour_auto = colour and cfg.model.albedo_colour == "auto"
    if colour:
        model["albedo_colour"] = "rgb" if colour_auto else cfg.model.albedo_colour
    cfg0 = _config_for(cfg, model)
    template, start = initial_params(sc, cfg0, lights, log)
    wd = start["working_distance"]
    # every later start at that distance
    cfg = cfg.model_copy(update={"fit": cfg.fit.model_copy(update={"init_depth": wd["value"]})})
    cfg0 = _config_for(cfg, model)
    template = as_dtype(template, dtype)

    if light_auto and (point_like or area_declared):
        dev = directional_deviation(lights, sc.camera, template.depth, sc.mask)
        directional = (dev["max_angle_deg"] < cfg.model.directional_tolerance_deg
                       and dev["max_irradiance_spread"] < 0.02)
        note = (f"over the object each light's direction varies by up to {dev['max_angle_deg']:.2f} deg and its "
                f"irradiance factor by {100 * dev['max_irradiance_spread']:.1f} %: "
                + ("a directional model suffices" if directional else "a point model is needed"))
        say(f"model auto: {note}")
        lad.rungs.append(Rung("directional (analysis)", {"light": "directional"}, 0, None, None, None, 0.0,
                              directional, note))
        if directional:
            centre = _centre(sc.camera, template.depth, sc.mask)
            lights = richer_lights(lights, "directional", centre)
            template = eqx.tree_at(lambda p: p.lights, template, lights)
            model["light"] = "directional"

    if colour_auto:
        # grey ⊂ RGB, judged like the albedo's extent below, and first: one albedo for every
        # channel (a grey object under white lights) against one per channel
        grey_t = _with_albedo(template, jnp.mean(template.material.albedo, -1))
        if not lad.start_choice(dict(model, albedo_colour="grey"), grey_t, dict(model, albedo_colour="rgb"), template,
                                "one albedo for every channel, projected", "an albedo per channel, projected"):
            model["albedo_colour"], template = "grey", grey_t

    if albedo_auto:
        # uniform ⊂ per pixel, judged before any fit at the least-squares start (both albedos
        # projected there): a textured object skips the uniform fit it would not keep
        per_pays = lad.start_choice(dict(model, albedo="uniform"), template, dict(model, albedo="per_pixel"), template,
                                    "albedo projected, uniform", "albedo projected per pixel")
        model["albedo"] = "per_pixel" if per_pays else "uniform"

    def stages_for(m):
        return _stages(cfg, m.get("specular") == "per_pixel", _rung_globals(m))

    params, rung = lad.fit(model, template, stages_for(model), note="the simplest model: fitted in full")
    lad.keep(model, params, rung)
    say(_rung_line(rung))

    def consider(cand, probed, rung, ref, lights):
        """Keep ``cand`` when its probe pays: fit it in full as a plain fit of that model would,
        from the configured start (``initial_params``, e.g. the Blinn–Phong start that
        estimates the lobe) with ``lights`` at their nesting values.  Neither the last fit's
        shape nor the probed values are a good start: the depth scale is the least observed
        direction of a near-light fit and a model that misfits drifts along it (a point model of
        area-lit data moves the object towards the lights); values probed on that shape carry
        the drift, and the (depth scale, radius) valley keeps a fit started there."""
        ok = rung.held_out_error is None or np.isfinite(rung.held_out_error)
        if ok and lad.pays(rung, ref):
            lad.rungs.append(rung)
            restart = as_dtype(initial_params(sc, _config_for(cfg, cand), lights)[0], dtype)
            params, full = lad.fit(cand, restart, stages_for(cand), note="kept: fitted in full from the start")
            if full.held_out_error is not None and not np.isfinite(full.held_out_error):
                full.note = "refit diverged: dropped"
                lad.rungs.append(full)
                say(_rung_line(rung) + "\n" + _rung_line(full))
                return False
            if not lad.pays(full):
                # the probe's gain did not survive the full fit (measured like the kept fit)
                full.note = "fitted in full: does not pay against the kept fit"
                lad.rungs.append(full)
                say(_rung_line(rung) + "\n" + _rung_line(full))
                return False
            lad.keep(cand, params, full)
            say(_rung_line(rung) + "\n" + _rung_line(full))
            return True
        rung.note += (f"; does not pay (kept model measured so: held-out {_fmt(ref[0])}, BIC {_fmt(ref[1])})"
                      if ref is not None else "; does not pay") if ok else "; diverged"
        lad.rungs.append(rung)
        say(_rung_line(rung))
        return False

    probes = {}  # a probe made from the kept fit, reused while that fit is still the kept one

    def probe_light(step, note=""):
        key = (lad.kept_count, step, lad.model["light"] == "spot" or lad.model.get("spot", False))
        if key not in probes:
            centre = _centre(sc.camera, lad.params.depth, sc.mask)
            cand = dict(lad.model, light=step, spot=key[2])
            lts = richer_lights(lad.params.lights, step, centre, cfg.model.light_radius_init)
            tmpl = eqx.tree_at(lambda p: p.lights, lad.params, lts)
            ref = lad.reference()
            probed, rung = lad.probe(cand, tmpl, PROBE_VARIABLES[step], note="probe: shape held, albedo projected" + note)
            probes[key] = (cand, probed, rung, ref, lts)
        return probes[key]

    def probe_ambient():
        key = (lad.kept_count, "ambient")
        if key not in probes:
            # a Lambertian fit absorbs an offset into its shape (a ring of lights sees b much as
            # normals flattened towards the camera), so with the shape held no offset pays: the
            # probe frees the offset and the shape's relief scale (the flattening) together
            cand = dict(lad.model, ambient=True)
            ref = lad.reference()
            probed, rung = lad.probe(cand, lad.params, ("ambient", RELIEF),
                                     note="probe: offset and relief scale free, albedo projected")
            probes[key] = (cand, probed, rung, ref, lad.params.lights)
        return probes[key]

    def climb_lights(note=""):
        for step in ("spot", "sphere"):
            consider(*probe_light(step, note))

    def climb_area(note=""):
        # the declared discs or polygons against their point limit: nothing else to fit (the rig
        # gives their size), the shape held but for its distance from the camera (a point model
        # of area-lit data moves the object towards the lights), the albedo projected
        cand = dict(lad.model, light=light_model_name(data_lights))
        ref = lad.reference()
        _, rung = lad.probe(cand, eqx.tree_at(lambda p: p.lights, lad.params, data_lights), (DEPTH_SCALE,),
                            note="probe: the declared area lights, the shape's distance free, albedo projected" + note)
        consider(cand, None, rung, ref, data_lights)

    def climb_ambient():
        consider(*probe_ambient())

    def consider_albedo(cand, cand_params, note):
        """A richer albedo probed at the kept shape by projection alone (L2 scores, as at the start)."""
        base = lad.projected(lad.model, lad.params, l2=True)
        rung = lad.projected(cand, cand_params, l2=True, note=note)
        consider(cand, None, rung, (base.held_out_error, base.bic), lad.params.lights)

    if albedo_auto and lad.model["albedo"] == "uniform":
        # the uniform albedo fitted: the per-pixel one probed at its shape
        consider_albedo(dict(lad.model, albedo="per_pixel"), lad.params,
                        "probe: shape held, albedo projected per pixel (L2 scores)")

    # an ambient offset and an area light's wrap past the terminator both brighten the dim
    # side: whichever probe explains more of the held-out images is climbed first, and the other
    # is probed again from it
    climb_point = light_auto and model["light"] == "point" and not area_declared
    ambient_first = False
    if refl_auto and climb_point:
        def gain(probe):  # held-out error relative to the kept model measured as the probe was
            _, _, rung, ref, _ = probe
            base = ref[0] if ref is not None else lad.last_kept().held_out_error
            if rung.held_out_error is None or base is None:
                return 1.0
            return rung.held_out_error / base
        ambient_first = gain(probe_ambient()) < gain(probe_light("sphere"))
    if refl_auto and ambient_first:
        climb_ambient()
    if climb_point:
        climb_lights()
    climb_area_lights = area_declared and lad.model["light"] == "point"
    if climb_area_lights:
        climb_area()
    lights_climbed = lad.model["light"]

    if refl_auto:
        # the lobe is tried whether or not the offset paid: the two are independent additions
        if not ambient_first:
            climb_ambient()
        cand = dict(lad.model, reflectance="blinn_phong", specular="global")
        tmpl = eqx.tree_at(lambda p: p.material, lad.params,
                           _specular_material(lad.params.material, cfg, False, sc.shape))
        ref = lad.reference()
        probed, rung = lad.probe(cand, tmpl, PROBE_VARIABLES["blinn_phong"], note="probe: shape held, albedo projected")
        if consider(cand, probed, rung, ref, lad.params.lights):
            cand = dict(lad.model, specular="per_pixel")
            tmpl = eqx.tree_at(lambda p: p.material, lad.params,
                               _specular_material(lad.params.material, cfg, True, sc.shape))
            params, rung = lad.fit(cand, tmpl, stages_for(cand), note="specular map fitted with the shape")
            if lad.pays(rung) and np.isfinite(rung.held_out_error or 0.0):
                lad.keep(cand, params, rung)
            else:
                rung.note += "; does not pay"
                lad.rungs.append(rung)
            say(_rung_line(rung))

        # highlights the Lambertian rungs misfit can hide what the lights need: with the lobe
        # kept and the lights still point lights, their rungs are probed once more
        if lad.model["reflectance"] != "lambert" and light_auto and lights_climbed == "point":
            (climb_area if climb_area_lights else climb_lights)(note=" (again, with the lobe)")

    if albedo_auto and lad.model["albedo"] == "per_pixel":
        # the start can favour a per-pixel albedo that only absorbed the start's shape error (an
        # unmodelled offset, near lights): at the final shape the uniform albedo is probed again
        # and, when the per-pixel one does not pay against it, fitted in full and kept unless
        # the per-pixel fit then pays against that
        cand = dict(lad.model, albedo="uniform")
        uni = lad.projected(cand, lad.params, l2=True, note="probe at the chosen fit: albedo projected, uniform (L2 scores)")
        per = lad.projected(lad.model, lad.params, l2=True)
        if lad.pays(per, (uni.held_out_error, uni.bic)):
            uni.note += "; the per-pixel albedo pays against it"
            lad.rungs.append(uni)
            say(_rung_line(uni))
        else:
            lad.rungs.append(uni)
            kept = lad.last_kept()
            restart = as_dtype(initial_params(sc, _config_for(cfg, cand), lad.params.lights)[0], dtype)
            params, full = lad.fit(cand, restart, stages_for(cand), note="fitted in full from the start")
            ok = full.held_out_error is None or np.isfinite(full.held_out_error)
            if ok and not lad.pays(kept, (full.held_out_error, full.bic)):
                lad.keep(cand, params, full)
            else:
                full.note += "; the per-pixel fit pays against it" if ok else "; diverged"
                lad.rungs.append(full)  # the per-pixel fit stays the result (lad.kept_result)
            say(_rung_line(uni) + "\n" + _rung_line(full))

    if colour_auto and lad.model.get("albedo_colour") == "grey":
        # the grey albedo kept: one per channel probed at the chosen shape
        rgb_t = _with_albedo(lad.params, jnp.repeat(lad.params.material.albedo[..., None], sc.images.shape[-1], -1))
        consider_albedo(dict(lad.model, albedo_colour="rgb"), rgb_t,
                        "probe at the chosen fit: an albedo per channel, projected (L2 scores)")

    # every full fit was on all images: the last kept one is the result
    chosen = lad.model
    say(f"model auto: chose {_name(chosen)}")
    t_sel = time.perf_counter() - t_start
    result = lad.kept_result
    result.model.setdefault("ambient", False)  # the fitted offset when the chosen model has one
    # the ladder's name: a declared disc's point limit is a point light (with the emitter's cosine)
    result.model["light"] = chosen["light"]
    result.model.update({"selected": True, "ladder": [dataclasses.asdict(r) for r in lad.rungs],
                         "held_out_images": [int(i) for i in np.nonzero(lad.held)[0]],
                         "selection_s": t_sel})
    result.init["working_distance"] = wd
    result.timing["selection_s"] = t_sel
    result.timing["total_s"] = time.perf_counter() - t_start
    return result


def _fmt(x) -> str:
    return "-" if x is None else f"{x:.4e}"


def _rung_line(r: Rung) -> str:
    return (f"  ladder {r.name:<32} params {r.parameters:7d}  train cost {_fmt(r.train_cost)}  "
            f"held-out {_fmt(r.held_out_error)}  BIC {_fmt(r.bic)}  {r.seconds:6.1f} s  "
            f"{'KEPT' if r.kept else '    '}  {r.note}")


def ladder_table(ladder: list[dict]) -> str:
    """The ladder as printed by the CLI: one line per candidate."""
    return "\n".join(_rung_line(Rung(**r)) for r in ladder)
