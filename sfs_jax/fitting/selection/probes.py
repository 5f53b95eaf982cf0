"""The ladder's pieces: which images are held out, how far point lights are from directional
ones, the next rung's lights and parameters, the held-out error, and the probe — a rung's new
parameters fitted with the shape held and the albedo eliminated in closed form (variable
projection, :func:`projected_residuals`)."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ...config import Config
from ...energy import to_physical
from ...model import lights as L
from ...model.camera import backproject
from ...model.reflectance import Material
from ...model.render import SceneParams, as_channels, render
from ...scene import Scene
from ...solvers.dense import dense_levenberg_marquardt

__all__ = [
    "DEPTH_SCALE",
    "PROBE_STEPS",
    "PROBE_VARIABLES",
    "RELIEF",
    "RUNG_VARIABLES",
    "SHAPE_PROBES",
    "SPOT_EXPONENT_INIT",
    "count_parameters",
    "directional_deviation",
    "held_out_error",
    "held_out_images",
    "probe_params",
    "project_albedo",
    "project_albedo_jit",
    "projected_residuals",
    "render_jit",
    "richer_lights",
    "solve_projected",
    "specular_material",
    "surface_centre",
    "with_albedo",
    "with_relief",
    "without_images",
]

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


def held_out_images(num_images: int, every: int = 4) -> np.ndarray:
    """(K,) bool: the images held out while choosing — every ``every``-th from image 1 (image 0
    carries the gauge), none when there are fewer than 4 images."""
    held = np.zeros(num_images, bool)
    if num_images >= 4:
        held[1::every] = True
    return held


def without_images(scene: Scene, held) -> Scene:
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
    ang, spread = direction_spread(lights, jnp.asarray(X))
    return {"max_angle_deg": float(ang), "max_irradiance_spread": float(spread)}


@eqx.filter_jit
def direction_spread(lights, X):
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


def surface_centre(camera, depth, mask):
    """The mean of the surface points over the mask (camera frame)."""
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
        fall = L.PowerFalloff(
            axis, jnp.full((k,), SPOT_EXPONENT_INIT, dtype), jnp.full((k,), -1.0, dtype), jnp.full((k,), 0.02, dtype)
        )
        return eqx.tree_at(lambda li: li.falloff, lights, fall)
    if rung == "sphere":
        k = lights.intensity.shape[0]
        return L.SphereLight(
            lights.position, jnp.full((k,), radius_init, dtype), lights.intensity, lights.attenuation, lights.falloff
        )
    raise ValueError(rung)


def specular_material(mat: Material, cfg: Config, per_pixel: bool, shape) -> Material:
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
    pred = np.asarray(as_channels(render_jit(params, scene.camera, jnp.asarray(scene.mask)), scene.images), np.float64)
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
    at = lambda v: eqx.tree_at(
        lambda p: p.material.albedo, params, jnp.broadcast_to(v, jnp.shape(mat.albedo)).astype(mat.albedo.dtype)
    )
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
    return (
        jnp.where(
            jnp.broadcast_to(den, shape) > 0,
            jnp.clip(a, 1e-4, None),
            jnp.asarray(mat.albedo) * jnp.ones(shape, a.dtype),
        ),
        A,
        B,
    )


#: most LM steps of a probe
PROBE_STEPS = 20
#: probe variables (not a model's): log s of the shape's relief scale (:func:`with_relief`) and
#: of its distance from the camera (z' = s·z)
RELIEF = "relief"
DEPTH_SCALE = "depth_scale"
SHAPE_PROBES = (RELIEF, DEPTH_SCALE)

# compiled once per shape: scoring a rung op by op cost as much as a probe's solve
render_jit = eqx.filter_jit(render)
project_albedo_jit = eqx.filter_jit(project_albedo)


def expand_shared(free, problem) -> dict:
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


def reshape_depth(params: SceneParams, shape: dict, mask) -> SceneParams:
    """``params`` with a probe's shape variables applied: the relief scale, then the distance."""
    if RELIEF in shape:
        params = with_relief(params, shape[RELIEF], mask)
    if DEPTH_SCALE in shape:
        params = eqx.tree_at(lambda p: p.depth, params, params.depth * jnp.exp(shape[DEPTH_SCALE]))
    return params


def probe_params(free: dict, problem) -> SceneParams:
    """The scene parameters at a probe's free values: shared values broadcast, the shape
    variables (:data:`SHAPE_PROBES`) applied."""
    free = dict(free)
    shape = {n: free.pop(n) for n in SHAPE_PROBES if n in free}
    return reshape_depth(to_physical(expand_shared(free, problem), problem), shape, problem.mask)


def projected_residuals(free, problem):
    """Data residuals (robust when the problem's loss is) with the albedo eliminated by
    :func:`project_albedo`: a function of the global parameters alone (variable projection).
    A scalar given for a per-light variable is shared by all lights; ``free['relief']`` (a
    probe's own variable, not a model's) scales the depth's relief (:func:`with_relief`),
    ``free['depth_scale']`` its distance from the camera."""
    params = probe_params(free, problem)
    a, A, B = project_albedo(params, problem)
    w = problem.weights if A.ndim == 3 else problem.weights[..., None]
    a = a[..., None] if a.ndim < A.ndim - 1 else a  # a grey albedo of colour images
    r = jnp.sqrt(w) * (problem.images - (a[None] * A + B))
    return problem.loss.data_residual(r)


@eqx.filter_jit
def solve_projected(free0, problem, max_steps: int):
    # a few shared values: a small dense LM (an optimistix solve took longer to trace and
    # lower than to run: most of a probe's time on a small image)
    return dense_levenberg_marquardt(projected_residuals, free0, problem, max_steps, rtol=1e-5, atol=1e-7)


def with_albedo(params: SceneParams, a) -> SceneParams:
    return eqx.tree_at(lambda p: p.material.albedo, params, a.astype(params.material.albedo.dtype))
