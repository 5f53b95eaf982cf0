"""Classical photometric stereo: the fitter's initialisation and a method of its own.

* :func:`woodham` — least-squares Lambertian photometric stereo (Woodham 1980;
  docs/model.md, Baselines: Woodham least squares): per pixel G = (LᵀWL)⁻¹ LᵀW I, albedo a = |G|, normal n = G/a, with W the 0/1
  weights of the valid (unshadowed, unsaturated) observations.
* :func:`near_light_ps` — the same solve iterated for near point / spot lights: the light
  matrix rows E'_k(X)·l_k(X) depend on the surface points X, so alternate between solving the
  normals at the current points and integrating them back to depth (:mod:`sfs_jax.integration`).

Both are pure JAX (jit / vmap / grad work); they take NumPy or JAX arrays and return JAX arrays
(``np.asarray`` converts them).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .errors import InputError
from .integration import integrate_normals
from .model._math import det3, dot, safe_normalize, small_inverse
from .model.camera import backproject
from .model.lights import num_lights

__all__ = ["woodham", "near_light_ps", "light_rows"]

FALLBACK_NORMAL = (0.0, 0.0, -1.0)  # facing the camera

#: near-light least squares integrates its normals with the slope clamp n·d ≤ -GRAZING
#: (:func:`~sfs_jax.integration.gradients_from_normals`; d the pixel's ray): a normal solved at
#: the wrong points of the first rounds can come out grazing or back-facing at a silhouette, and
#: the integrator's default 1e-3 turns it into a log-depth step of up to 1/(f·1e-3) per pixel
#: (4.2 at f = 239 px, against ≤ 0.26 on the true sphere of ``mitsuba_dev/sphere_spot_narrow``):
#: the rim is thrown to 10-100x the working distance, out of the cones of narrow spots, whose
#: rows are then 0 there, and the rounds diverge (that scene with its shadow and coverage maps
#: as the valid mask, at the true median depth: 23.3° mean error and depths up to 148 instead
#: of 1.89° and ≤ 4.68; the slope bound 1/(f·GRAZING) = 0.42 per pixel stays above the true 0.26)
GRAZING = 1e-2


# --------------------------------------------------------------------------- Woodham


def _normal_equations(rows, intensity, weights):
    """Per-pixel A = Σ_k w_k L_k L_kᵀ (H, W, 3, 3) and b = Σ_k w_k L_k I_k (H, W, 3)."""
    A = jnp.einsum("khw,khwi,khwj->hwij", weights, rows, rows)
    b = jnp.einsum("khw,khwi,khw->hwi", weights, rows, intensity)
    return A, b


def _well_posed(A, count, rcond):
    """At least 3 valid observations whose light rows span 3-D: det A > rcond·(tr A / 3)³."""
    tr = jnp.trace(A, axis1=-2, axis2=-1)
    return (count >= 3) & (det3(A) > rcond * (tr / 3.0) ** 3)


def _solve_pixels(A, b, ok):
    """G = A⁻¹ b where ``ok``; the identity stands in elsewhere so nothing is singular."""
    eye = jnp.eye(3, dtype=A.dtype)
    A = jnp.where(ok[..., None, None], A, eye)
    b = jnp.where(ok[..., None], b, 0.0)
    return jnp.einsum("...ij,...j->...i", small_inverse(A), b)


def _albedo_given_normals(normals, rows, images, weights):
    """Least-squares albedo per channel with n fixed: a = Σ w s I / Σ w s², s_k = n·L_k.
    For the normal n = G/|G| of the grey solve this is exactly |G|."""
    s = dot(normals[None], rows)  # (K, H, W)
    num = jnp.einsum("khw,khw...->hw...", weights * s, images)
    den = jnp.sum(weights * s * s, axis=0)
    den = den.reshape(den.shape + (1,) * (images.ndim - 3))
    ok = den > 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


def light_rows(light_dirs, shape):
    """The light matrix rows as a per-pixel array (K, H, W, 3) from (K, 3) or (K, H, W, 3)."""
    light_dirs = jnp.asarray(light_dirs)
    k = light_dirs.shape[0]
    if light_dirs.ndim == 2:
        return jnp.broadcast_to(light_dirs[:, None, None, :], (k,) + tuple(shape) + (3,))
    return light_dirs


def _check_woodham_inputs(images, light_dirs, mask, valid, intensities):
    if images.ndim not in (3, 4):
        raise InputError(f"images must be (K, H, W) or (K, H, W, C), got shape {images.shape}")
    k, h, w = images.shape[:3]
    if light_dirs.shape not in ((k, 3), (k, h, w, 3)):
        raise InputError(
            f"light_dirs must be (K, 3) or (K, H, W, 3) = ({k}, 3) or ({k}, {h}, {w}, 3), "
            f"got shape {light_dirs.shape}: give one light per image"
        )
    if mask is not None and mask.shape != (h, w):
        raise InputError(f"mask must be (H, W) = ({h}, {w}), got shape {mask.shape}")
    if valid is not None and valid.shape != (k, h, w):
        raise InputError(f"valid must be (K, H, W) = ({k}, {h}, {w}), got shape {valid.shape}")
    if k < 3:
        raise InputError(f"photometric stereo needs at least 3 images, got {k}")
    if intensities is not None and intensities.shape not in ((k,), (k,) + images.shape[3:]):
        raise InputError(f"intensities must be (K,) or (K, C), got shape {intensities.shape} for images {images.shape}")


def woodham(
    images, light_dirs, mask=None, valid=None, intensities=None, rcond: float = 1e-6, return_flags: bool = False
):
    """Least-squares Lambertian photometric stereo, I_k = a · (n · L_k).

    Parameters
    ----------
    images : (K, H, W) or (K, H, W, C) linear intensities.
    light_dirs : (K, 3) directions towards the lights (camera frame), or per-pixel rows
        (K, H, W, 3), e.g. E'_k(X)·l_k(X) of near lights.  Their lengths are the light
        intensities (unit vectors: intensity 1).
    mask : (H, W) bool; outside it the normal is (0, 0, -1) and the albedo 0.
    valid : (K, H, W) bool, the observations to use (not shadowed, not saturated).
    intensities : (K,) or (K, C); images are divided by them first (as DiLiGenT prescribes).
    rcond : a pixel is solved when it has ≥ 3 valid observations with non-zero rows and
        det(LᵀWL) > rcond·(tr(LᵀWL)/3)³; elsewhere it falls back to n = (0, 0, -1) (facing the
        camera) with the least-squares albedo for that normal.
    return_flags : also return the (H, W) bool map of pixels solved (not fallen back).

    Returns
    -------
    normals (H, W, 3) unit, albedo (H, W) or (H, W, C) [, solved (H, W)].
    Colour images: the normals are solved on the channel mean, then the albedo per channel by
    least squares with the normal fixed (for grey images this equals |G|).
    """
    images, light_dirs = jnp.asarray(images), jnp.asarray(light_dirs)
    mask = None if mask is None else jnp.asarray(mask, bool)
    valid = None if valid is None else jnp.asarray(valid, bool)
    intensities = None if intensities is None else jnp.asarray(intensities)
    _check_woodham_inputs(images, light_dirs, mask, valid, intensities)
    k, h, w = images.shape[:3]
    dtype = jnp.result_type(images.dtype, light_dirs.dtype, float)
    images = images.astype(dtype)
    if intensities is not None:
        images = images / intensities.reshape(intensities.shape[:1] + (1, 1) + intensities.shape[1:])
    mask = jnp.ones((h, w), bool) if mask is None else mask
    weights = mask[None] if valid is None else valid & mask[None]
    weights = jnp.broadcast_to(weights, (k, h, w)).astype(dtype)
    rows = light_rows(light_dirs, (h, w)).astype(dtype)

    grey = images if images.ndim == 3 else jnp.mean(images, axis=-1)
    A, b = _normal_equations(rows, grey, weights)
    # an observation with a zero row (a spot whose cone misses the point: E' = 0) carries no
    # information about n and does not count towards the 3 a pixel needs
    informative = weights * (jnp.sum(rows * rows, axis=-1) > 0)
    ok = mask & _well_posed(A, jnp.sum(informative, axis=0), rcond)
    G = _solve_pixels(A, b, ok)
    fallback = jnp.array(FALLBACK_NORMAL, dtype)
    normals = jnp.where(ok[..., None], safe_normalize(G, fallback=fallback), fallback)
    albedo = _albedo_given_normals(normals, rows, images, weights)
    albedo = jnp.where(mask.reshape(mask.shape + (1,) * (albedo.ndim - 2)), albedo, 0.0)
    return (normals, albedo, ok) if return_flags else (normals, albedo)


# --------------------------------------------------------------------------- near lights


def _near_light_rows(lights, points):
    """Per-pixel light matrix rows E'_k(X) · l_k(X), (K, H, W, 3), for a stacked rig."""

    def one(light):
        l, e = light.specular_source(points)
        return e[..., None] * l

    return jax.vmap(one)(lights)


@eqx.filter_jit
def _near_light_iterations(images, lights, camera, mask, valid, depth0, median_depth, iterations, method):
    def step(_, carry):
        z, _, _ = carry
        rows = _near_light_rows(lights, backproject(camera, z))
        n, a = woodham(images, rows, mask, valid)
        z = integrate_normals(n, mask, camera, method=method, median_depth=median_depth, solver="cg", eps=GRAZING)
        return z, n, a

    h, w = mask.shape
    n0 = jnp.zeros((h, w, 3), depth0.dtype)
    a0 = jnp.zeros((h, w) + images.shape[3:], depth0.dtype)
    return jax.lax.fori_loop(0, iterations, step, (depth0, n0, a0))


def near_light_ps(
    images, lights, camera, mask, depth_init, iterations: int = 5, valid=None, method: str = "masked_poisson"
):
    """Photometric stereo under near point / spot lights, by iterated least squares.

    Each iteration: back-project the current depth to points X; evaluate each light's rows
    E'_k(X)·l_k(X) (``light.specular_source``, vmapped over the rig); solve :func:`woodham`
    per pixel; integrate the normals to depth (:func:`~sfs_jax.integration.integrate_normals`,
    perspective log-depth for a pinhole, grazing normals clamped at n·d = -:data:`GRAZING`); fix
    the unknown scale (shift, orthographic) by setting the median depth over the mask to that of
    ``depth_init`` — the known working distance.

    Parameters
    ----------
    images : (K, H, W[, C]); lights : a stacked light module with leading axis K
        (:func:`sfs_jax.model.lights.stack`); camera : pinhole or orthographic; mask : (H, W) bool;
    depth_init : scalar or (H, W) starting depth (its median over the mask fixes the scale);
    iterations : number of solve-and-integrate rounds;
    valid : (K, H, W) bool observations to use (e.g. ``images > threshold`` to drop shadows);
    method : integrator, ``"masked_poisson"`` (matrix-free CG, handles any mask), ``"poisson"``
        or ``"fft"`` (full rectangle).

    Returns
    -------
    normals (H, W, 3), albedo (H, W[, C]), depth (H, W): the normals and albedo solved at the
    last points, and the depth integrated from them.
    """
    images = jnp.asarray(images)
    mask = jnp.asarray(mask, bool)
    if images.ndim not in (3, 4):
        raise InputError(f"images must be (K, H, W) or (K, H, W, C), got shape {images.shape}")
    if num_lights(lights) != images.shape[0]:
        raise InputError(f"{images.shape[0]} images but {num_lights(lights)} lights: give one light per image")
    if mask.shape != images.shape[1:3]:
        raise InputError(f"mask must be (H, W) = {images.shape[1:3]}, got shape {mask.shape}")
    if iterations < 1:
        raise InputError(f"iterations must be ≥ 1, got {iterations}")
    # the widest of the images, the rig and the camera (a float64 fit of float32 images)
    dtype = jnp.result_type(images.dtype, float, *jax.tree.leaves(eqx.filter((lights, camera), eqx.is_inexact_array)))
    depth0 = jnp.broadcast_to(jnp.asarray(depth_init, dtype), mask.shape)
    if not camera.orthographic and not bool(jnp.all(depth0[mask] > 0)):
        raise InputError("depth_init must be > 0 inside the mask for a pinhole camera (depth along the optical axis)")
    median_depth = jnp.median(depth0[mask])
    valid = None if valid is None else jnp.asarray(valid, bool)
    z, n, a = _near_light_iterations(
        images.astype(dtype), lights, camera, mask, valid, depth0, median_depth, iterations, method
    )
    return n, a, z
