"""The fitting energy (docs/model.md, Energy) as residuals over a pytree of free variables.

Variables are held *raw* (unconstrained); :data:`TRANSFORMS` maps each to its physical value
(positivity by ``exp``/``softplus``).  A :class:`Problem` holds the data and everything that
is fixed; ``residuals(free, problem)`` returns the residual pytree whose squared sum is

    E = Σ_k Σ_i ρ_η1(Î_ki - I_ki) + λ1 Σ_i Σ_{j∈N(i)} ρ_η2(a_j - a_i)/d_ji
        + λ2 Σ_i Σ_{j∈N(i)} ρ_η3(s_j - s_i)/d_ji + λ_z Σ (z_j - z_i)²/d_ji + Σ_m w_m (z_m - ẑ_m)²

Gauge (the scale the images cannot observe): albedo × light intensity × gain have one free
scale; when more than one of them is free, light 0's intensity and image 0's gain are held
at their initial values.  Under orthographic directional lighting the mean depth is not
observed either; a weak residual holds it at its initial value.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from .errors import InputError
from .losses import loss_switch, smoothness_residuals, switched_residual
from .model._math import safe_normalize
from .model.camera import backproject, view_directions
from .model.geometry import (
    depth_gradients,
    neighbour_distances,
    normals_from_gradients,
    safe_reciprocal,
)
from .model.render import SceneParams, as_channels, shade_images
from .variables import ALL_VARS, GLOBAL_VARS, PIXEL_FIELDS  # the names, JAX-free (the config checks them)

__all__ = [
    "PIXEL_FIELDS",
    "GLOBAL_VARS",
    "ALL_VARS",
    "LossWeights",
    "Problem",
    "uniform_albedo_raw",
    "to_raw",
    "gauge_anchors",
    "to_physical",
    "residuals",
    "local_images",
    "local_quantities",
    "depth_from_raw",
    "depth_reference",
    "depth_local_quantities",
    "local_normals",
    "differenced_depth",
    "energy",
    "prior_terms",
    "prior_residuals",
    "data_residuals_local",
]


def _softplus_inv(x):
    x = jnp.maximum(x, 1e-6)
    return x + jnp.log(-jnp.expm1(-x))


class LossWeights(eqx.Module):
    """Weights of the energy terms.

    The values are dynamic (annealing them does not recompile); which prior terms exist and
    which are robust is static: a term with weight 0 is left out, ``eta_albedo=None`` means L2.
    The data term's loss is dynamic too: ``eta=None`` (L2) or η (Geman–McClure) is held as the
    switch (``inv_eta``, ``eta_gain``) of :func:`~sfs_jax.losses.switched_residual`, so an L2
    stage and a robust stage share one compiled program.  ``dtype`` the problem's (default:
    JAX's float): a float32 fit run with x64 enabled must not have its residuals promoted to
    float64 by its weights."""

    inv_eta: Array
    eta_gain: Array
    lambda_albedo: Array
    eta_albedo: Array | None
    lambda_specular: Array
    eta_specular: Array | None
    lambda_depth: Array
    depth_prior_weight: Array
    #: the weight of the albedo bound's residual (0: no bound; see :func:`albedo_bound_residuals`)
    albedo_bound_weight: Array
    terms: tuple = eqx.field(static=True)

    def __init__(
        self,
        eta=None,
        lambda_albedo=0.0,
        eta_albedo=None,
        lambda_specular=0.0,
        eta_specular=None,
        lambda_depth=0.0,
        depth_prior_weight=1.0,
        albedo_bound_weight=0.0,
        dtype=None,
    ):
        # host arrays: a device array per weight cost a dispatch each, most of a rung's scoring
        dt = jnp.result_type(float) if dtype is None else dtype
        f = lambda x: None if x is None else np.asarray(x, dt)  # noqa: E731
        for name, val in (("eta", eta), ("eta_albedo", eta_albedo), ("eta_specular", eta_specular)):
            if val is not None and not val > 0:
                raise InputError(f"loss.{name} must be > 0 (or null for L2), got {val}")
        for name, val in (
            ("lambda_albedo", lambda_albedo),
            ("lambda_specular", lambda_specular),
            ("lambda_depth", lambda_depth),
            ("depth_prior_weight", depth_prior_weight),
            ("albedo_bound_weight", albedo_bound_weight),
        ):
            if not val >= 0:
                raise InputError(f"loss.{name} must be >= 0, got {val}")
        self.inv_eta, self.eta_gain = (f(v) for v in loss_switch(eta))
        self.eta_albedo, self.eta_specular = f(eta_albedo), f(eta_specular)
        self.lambda_albedo, self.lambda_specular = f(lambda_albedo), f(lambda_specular)
        self.lambda_depth, self.depth_prior_weight = f(lambda_depth), f(depth_prior_weight)
        self.albedo_bound_weight = f(albedo_bound_weight)
        self.terms = tuple(
            n
            for n, v in (
                ("albedo", lambda_albedo),
                ("specular", lambda_specular),
                ("depth", lambda_depth),
                ("albedo_bound", albedo_bound_weight),
            )
            if v > 0
        )

    def data_residual(self, x):
        """The data term's residual of an image difference x: x (L2) or the Geman–McClure one."""
        return switched_residual(x, self.inv_eta, self.eta_gain)


class Problem(eqx.Module):
    """Data and fixed quantities of a fit.

    images (K, H, W[, C]); mask (H, W); weights (K, H, W) in [0, 1] (0: no residual —
    outside the mask, saturated, known-bad); ``template`` the :class:`SceneParams` whose
    fixed parts are used as they are and whose free parts are overwritten by the variables;
    ``init_raw`` the raw variables at the start (gauge anchors); ``log_depth`` whether the
    depth variable is log z; ``known_depth``/``known_weight`` an optional partial-depth prior;
    ``depth_ref`` (:func:`depth_reference`): with it the depth variable is u = log(z/z₀),
    measured from the start z₀, whose differences are taken once in float64; ``cuts`` (cut_u,
    cut_v) the depth discontinuities no finite difference spans (:mod:`sfs_jax.model.geometry`),
    None for none.
    """

    images: Float[Array, "k h w ..."]
    mask: Bool[Array, "h w"]
    weights: Float[Array, "k h w"]
    camera: eqx.Module
    template: SceneParams
    init_raw: dict
    visibility: Float[Array, "k h w"] | None
    known_depth: Float[Array, "h w"] | None
    known_weight: Float[Array, "h w"] | None
    loss: LossWeights
    log_depth: bool = eqx.field(static=True, default=False)
    specular_per_pixel: bool = eqx.field(static=True, default=False)
    #: False: one albedo (per channel) for the whole object, its raw variable () or (C,)
    albedo_per_pixel: bool = eqx.field(static=True, default=True)
    gauge_depth: bool = eqx.field(static=True, default=False)
    anchors: tuple = eqx.field(static=True, default=())
    depth_ref: tuple | None = None
    #: log of the largest albedo the bound lets pass without a penalty, () or (C,): the start's
    #: median albedo times ``loss.albedo_bound``; None: unbounded
    log_albedo_cap: Array | None = None
    cuts: tuple | None = None


# --------------------------------------------------------------------------- raw <-> physical


def to_raw(params: SceneParams, names, log_depth=False) -> dict:
    """Raw (unconstrained) variables for ``names`` from physical parameters."""
    out = {}
    m = params.material
    L = params.lights
    for n in names:
        if n == "depth":
            out[n] = jnp.log(params.depth) if log_depth else params.depth
        elif n == "albedo":
            out[n] = jnp.log(jnp.maximum(m.albedo, 1e-6))
        elif n == "specular":
            out[n] = _softplus_inv(m.specular)
        elif n == "shininess":
            out[n] = jnp.log(m.shininess)
        elif n == "ambient":
            out[n] = jnp.asarray(m.ambient)
        elif n == "gain":
            out[n] = jnp.zeros_like(params.gain)
        elif n == "light_intensity":
            out[n] = jnp.zeros_like(L.intensity)
        elif n == "light_position":
            out[n] = L.position
        elif n == "light_axis":
            out[n] = L.falloff.axis
        elif n == "light_exponent":
            out[n] = jnp.log(jnp.maximum(L.falloff.exponent, 1e-6))
        elif n == "light_radius":
            out[n] = jnp.log(jnp.maximum(L.radius, 1e-9))
        else:
            raise InputError(f"unknown fit variable {n!r}; choose from {ALL_VARS}")
    return out


def _gauge_mask(n, anchored: bool, dtype):
    """Multiplier that holds element 0 at its initial value when ``anchored``."""
    return jnp.ones(n, dtype).at[0].set(0.0) if anchored else jnp.ones(n, dtype)


def uniform_albedo_raw(albedo, mask):
    """The raw variable of a uniform albedo: log of the albedo's mean over ``mask`` (per channel)."""
    m = jnp.asarray(mask, albedo.dtype)
    m = m if albedo.ndim == 2 else m[..., None]
    return jnp.log(jnp.maximum(jnp.sum(albedo * m, (0, 1)) / jnp.maximum(jnp.sum(m, (0, 1)), 1.0), 1e-6))


def gauge_anchors(names) -> tuple[str, ...]:
    """Variables whose element 0 is held at its initial value to fix the unobservable scale.

    Only albedo × intensity × gain is observed (one light per image); with albedo free, a
    free light intensity or gain is anchored at element 0.  Gain and light intensity cannot
    both be free: they multiply each image alike."""
    names = set(names)
    if {"gain", "light_intensity"} <= names:
        raise InputError(
            "fit variables 'gain' and 'light_intensity' cannot both be free: each image has "
            "one light, so only their product is observed; free one of them"
        )
    if "albedo" in names:
        return tuple(n for n in ("gain", "light_intensity") if n in names)
    return ()


def to_physical(raw: dict, problem: Problem) -> SceneParams:
    """Scene parameters with the variables in ``raw`` applied to the problem's template."""
    p = problem.template
    mat, L, gain = p.material, p.lights, p.gain
    depth = p.depth
    if "depth" in raw:
        depth = depth_from_raw(raw["depth"], problem)
        depth = jnp.where(problem.mask, depth, p.depth)
    if "albedo" in raw:
        a = jnp.exp(raw["albedo"])
        if not problem.albedo_per_pixel:  # a uniform albedo: one value (per channel) everywhere
            a = jnp.broadcast_to(a, jnp.shape(mat.albedo)).astype(mat.albedo.dtype)
        mat = eqx.tree_at(lambda m: m.albedo, mat, a)
    if "specular" in raw:
        mat = eqx.tree_at(lambda m: m.specular, mat, jax.nn.softplus(raw["specular"]))
    if "shininess" in raw:
        mat = eqx.tree_at(lambda m: m.shininess, mat, jnp.exp(raw["shininess"]))
    if "ambient" in raw:
        mat = eqx.tree_at(lambda m: m.ambient, mat, raw["ambient"])
    if "gain" in raw:
        g = raw["gain"] * _gauge_mask(gain.shape[0], "gain" in problem.anchors, gain.dtype)
        gain = gain * jnp.exp(g)
    if "light_intensity" in raw:
        k = L.intensity.shape[0]
        g = raw["light_intensity"] * _gauge_mask(k, "light_intensity" in problem.anchors, L.intensity.dtype)
        L = eqx.tree_at(lambda l: l.intensity, L, L.intensity * jnp.exp(g))
    if "light_position" in raw:
        L = eqx.tree_at(lambda l: l.position, L, raw["light_position"])
    if "light_axis" in raw:
        L = eqx.tree_at(lambda l: l.falloff.axis, L, safe_normalize(raw["light_axis"]))
    if "light_exponent" in raw:
        L = eqx.tree_at(lambda l: l.falloff.exponent, L, jnp.exp(raw["light_exponent"]))
    if "light_radius" in raw:
        L = eqx.tree_at(lambda l: l.radius, L, jnp.exp(raw["light_radius"]))
    return SceneParams(depth, mat, L, gain)


# --------------------------------------------------------------------------- residuals


def differenced_depth(camera, depth):
    """The field whose finite differences give the normals (as :func:`normals_from_depth`):
    the inverse depth 1/z under perspective (exact for planes), z itself orthographically."""
    return depth if camera.orthographic else safe_reciprocal(depth)


def local_quantities(depth, mask, camera, cuts=None):
    """The per-pixel quantities the images depend on: q = (z, g_u, g_v), the depth and the
    pixel differences of :func:`differenced_depth` — linear in that field for a fixed mask and
    ``cuts``."""
    gu, gv = depth_gradients(differenced_depth(camera, depth), mask, cuts)
    return depth, gu, gv


def depth_from_raw(u, problem: Problem):
    """The depth of the raw variable: z₀·e^u (relative, :func:`depth_reference`), e^u (log z) or u."""
    if problem.depth_ref is not None:
        return problem.depth_ref[0] * jnp.exp(u)
    return jnp.exp(u) if problem.log_depth else u


def depth_reference(camera, depth, mask, dtype, cuts=None) -> tuple:
    """(z₀, ∂g₀/∂u, ∂g₀/∂v): a start depth and the differences of its differenced field
    g₀ (:func:`differenced_depth`), taken in float64 and stored in ``dtype``.

    Depth held as log z in float32 quantises every pixel to 1.2e-7 in log z, and the normals
    are differences of neighbours that differ by ~1e-3: the fit's cost then has a rounding
    floor (6e-7 at the 128² sphere's float64 optimum) above the weakly observed depth scale,
    and float32 stops at a depth error of 2–4e-4.  Measured from z₀ (u = log z/z₀, small), the
    differences are g₀'s exact ones plus those of g − g₀, whose rounding scales with |u|.
    The differences run in NumPy (:mod:`sfs_jax.model.geometry` takes NumPy arrays as they are)."""
    z = np.asarray(depth, np.float64)
    cuts = None if cuts is None else tuple(np.asarray(c, bool) for c in cuts)
    gu, gv = depth_gradients(differenced_depth(camera, z), np.asarray(mask, bool), cuts)
    return tuple(jnp.asarray(a, dtype) for a in (np.asarray(depth), gu, gv))


def depth_local_quantities(raw: dict, params: SceneParams, problem: Problem):
    """:func:`local_quantities` at the raw variables: with a depth reference the differences
    are g₀'s plus those of g − g₀ = z₀·(e^u − 1) (orthographic) or (e^−u − 1)/z₀ (1/z)."""
    if problem.depth_ref is None or "depth" not in raw:
        return local_quantities(params.depth, problem.mask, problem.camera, problem.cuts)
    z0, gu0, gv0 = problem.depth_ref
    u = jnp.where(problem.mask, raw["depth"], 0.0)
    dg = z0 * jnp.expm1(u) if problem.camera.orthographic else jnp.expm1(-u) * safe_reciprocal(z0)
    du, dv = depth_gradients(dg, problem.mask, problem.cuts)
    return params.depth, gu0 + du, gv0 + dv


def local_normals(camera, z, gu, gv):
    """Normals from the local quantities (∂z/∂u = -z²·∂(1/z)/∂u under perspective)."""
    if camera.orthographic:
        return normals_from_gradients(camera, z, gu, gv)
    return normals_from_gradients(camera, z, -z * z * gu, -z * z * gv)


def local_images(z, zu, zv, params: SceneParams, problem: Problem):
    """Rendered images from per-pixel depth, depth differences and the material: a pointwise
    function of the pixels (no neighbours), which is what the structured solver exploits."""
    cam = problem.camera
    points = backproject(cam, z)
    normals = local_normals(cam, z, zu, zv)
    view = view_directions(cam, points)
    images, _ = shade_images(points, normals, view, params.material, params.lights, params.gain, problem.visibility)
    return images


def data_residuals_local(z, zu, zv, params: SceneParams, problem: Problem):
    """w · ρ-residual(Î - I) per image and pixel (K, H, W[, C])."""
    pred = as_channels(local_images(z, zu, zv, params, problem), problem.images)
    w = problem.weights
    if pred.ndim == 4:
        w = w[..., None]
    return w * problem.loss.data_residual(pred - problem.images)


def prior_terms(params: SceneParams, problem: Problem, free_names):
    """Smoothness and depth priors as a tuple of ``(kind, residuals)`` pairs; ``kind`` says
    which pixels a residual couples ("right"/"down": the edge from pixel i to its right or
    lower neighbour, "pixel": pixel i alone, "global": all pixels), which the structured
    solver uses to assemble its per-pixel blocks."""
    lw = problem.loss
    out = []
    if lw.terms:
        points = backproject(problem.camera, params.depth)
        dists = neighbour_distances(points, problem.mask, problem.cuts)

    def edges(field, lam, eta):
        r, d = smoothness_residuals(field, problem.mask, dists, lam, eta)
        return [("right", r), ("down", d)]

    if "albedo" in lw.terms and "albedo" in free_names and problem.albedo_per_pixel:
        out += edges(params.material.albedo, lw.lambda_albedo, lw.eta_albedo)
    if "specular" in lw.terms and "specular" in free_names and problem.specular_per_pixel:
        out += edges(params.material.specular, lw.lambda_specular, lw.eta_specular)
    if "depth" in lw.terms and "depth" in free_names:
        out += edges(params.depth, lw.lambda_depth, None)
    if problem.known_depth is not None and "depth" in free_names:
        w = jnp.sqrt(lw.depth_prior_weight * problem.known_weight)
        out.append(("pixel", jnp.where(problem.mask, w * (params.depth - problem.known_depth), 0.0)))
    if "albedo_bound" in lw.terms and "albedo" in free_names and problem.albedo_per_pixel:
        if problem.log_albedo_cap is not None:
            out.append(("pixel", albedo_bound_residuals(params.material.albedo, problem, lw.albedo_bound_weight)))
    if problem.gauge_depth and "depth" in free_names:
        m = problem.mask
        mean0 = jnp.sum(jnp.where(m, problem.template.depth, 0.0)) / jnp.sum(m)
        mean = jnp.sum(jnp.where(m, params.depth, 0.0)) / jnp.sum(m)
        out.append(("global", jnp.reshape(1e-2 * (mean - mean0), (1,))))
    return tuple(out)


def albedo_bound_residuals(albedo, problem: Problem, weight):
    """w · max(0, log a − log a_cap) per pixel (and channel), 0 outside the mask: a one-sided
    bound on the albedo (docs/model.md, Energy).  Below the cap it costs nothing; above it each
    factor e of excess costs w² per pixel, which a bounded robust data term cannot outbid."""
    tiny = jnp.finfo(albedo.dtype).tiny
    excess = jnp.maximum(jnp.log(jnp.maximum(albedo, tiny)) - problem.log_albedo_cap, 0.0)
    m = problem.mask if albedo.ndim == 2 else problem.mask[..., None]
    return jnp.where(m, weight * excess, 0.0)


def prior_residuals(params: SceneParams, problem: Problem, free_names):
    """The prior residual arrays of :func:`prior_terms`, without their kinds."""
    return tuple(r for _, r in prior_terms(params, problem, free_names))


def residuals(free: dict, problem: Problem):
    """All residuals of the energy at the free variables ``free`` (raw), as a tuple:
    (data (K, H, W[, C]), *priors)."""
    raw = {**problem.init_raw, **free}
    params = to_physical(raw, problem)
    z, zu, zv = depth_local_quantities(raw, params, problem)
    data = data_residuals_local(z, zu, zv, params, problem)
    return (data,) + prior_residuals(params, problem, free)


def energy(free: dict, problem: Problem):
    """E = Σ residual² (the robust energy of docs/model.md, Energy)."""
    return sum(jnp.sum(r * r) for r in residuals(free, problem))


#: :func:`energy` compiled once per problem structure (a stage's final cost, a rung's score:
#: evaluated op by op it took as long as a small fit's solve)
energy_jit = eqx.filter_jit(energy)
