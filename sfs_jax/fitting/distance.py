"""The working distance: how far the object is from the camera, the scale of the start.

A pinhole camera under near lights observes the absolute scale of the scene: the irradiance
falls as 1/r² and the direction to each light turns across the object, and both depend on where
the surface is, not only on its shape.  A capture rarely says the distance precisely, so:

* ``data.working_distance``, a rough figure the user measured (source ``config``), is the centre
  of the trials that refine it (:func:`sfs_jax.fitting.start.start_distance`); ``fit.init_depth`` is the
  start's median depth exactly, unrefined;
* otherwise, under near lights, it is **estimated** (:func:`estimate_working_distance`): a 1-D
  search over z₀ of the near-light least-squares residual (the images re-rendered from the
  least-squares normals, albedo and integrated depth at median depth z₀), whose shallow minimum
  lies in the fit's basin; the fit itself then moves the scale to where the images put it;
* an orthographic camera has no scale along the optical axis (only a shift): two fields of view;
* directional lights on a pinhole camera do not observe the scale: 1 (any positive value gives
  the same normals).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from ..baselines import near_light_ps
from ..model import lights as L
from ..model.reflectance import Material
from ..model.render import SceneParams, as_channels, render
from ..preprocess import block_all, downsample
from ..scene import Scene

__all__ = [
    "estimate_working_distance",
    "least_squares_residual",
    "object_centre",
    "observes_scale",
    "search_grid",
    "working_distance",
]

#: the search grid, relative to the lights' median distance from the camera: 1/8 to 8, 2^(1/4) apart
SEARCH_OCTAVES = (-3.0, 3.0)
SEARCH_STEP = 0.25
#: the search runs on the images block-averaged to about this many pixels a side: the residual's
#: minimum is a property of the whole object (1/r² and the turning light directions), and each
#: of the search's 25 points integrates the normals five times (at 128² that was 17.9 s of a
#: warm, profiled 36.5 s fit)
SEARCH_SIDE = 64
#: ... keeping at least this many mask pixels (a thin object stays at a finer grid)
SEARCH_MIN_PIXELS = 400


def observes_scale(scene: Scene, lights) -> bool:
    """Whether the images observe the absolute depth scale: a pinhole camera and lights at a
    finite position (point, spot, area)."""
    return not scene.camera.orthographic and not isinstance(lights, (L.DirectionalLight, L.HemisphereLight, L.SHLight))


def object_centre(scene: Scene, z: float) -> np.ndarray:
    """The camera-frame point on the mask's centroid ray at depth ``z``."""
    cam = scene.camera
    v, u = np.nonzero(scene.mask)
    uc, vc = u.mean(), v.mean()
    if cam.orthographic:
        return np.array([float(cam.scale) * (uc - float(cam.cx)), float(cam.scale) * (vc - float(cam.cy)), z])
    return np.array([(uc - float(cam.cx)) / float(cam.fx) * z, (vc - float(cam.cy)) / float(cam.fy) * z, z])


def least_squares_residual(scene: Scene, lights, z0: float, valid=None, iterations: int = 5) -> float:
    """RMS difference, over the valid pixels, between the images and the Lambertian rendering of
    the near-light least-squares solution (normals, albedo, integrated depth) at median depth z₀."""
    mask = jnp.asarray(scene.mask)
    images = jnp.asarray(scene.images)
    _, a, z = near_light_ps(images, lights, scene.camera, mask, z0, iterations=iterations, valid=valid)
    z = jnp.where(mask & jnp.isfinite(z) & (z > 0), z, z0)
    a = jnp.where(mask if a.ndim == 2 else mask[..., None], jnp.nan_to_num(a), 0.0)
    pred = render(
        SceneParams(z, Material(a, lobe="none"), lights, jnp.ones(scene.num_images, z.dtype)), scene.camera, mask
    )
    pred = as_channels(pred, images)
    w = jnp.broadcast_to(mask, images.shape[:3]) if valid is None else jnp.asarray(valid, bool)
    w = w if images.ndim == 3 else w[..., None]
    r = jnp.where(w, pred - images, 0.0)
    return float(jnp.sqrt(jnp.sum(r**2) / jnp.maximum(jnp.sum(jnp.broadcast_to(w, r.shape)), 1)))


def _light_distance(scene: Scene, lights) -> float:
    """The lights' median distance from the camera centre (the search grid's unit; a polygon's
    vertex mean stands for its position)."""
    if isinstance(lights, L.PolygonLight):
        pos = np.asarray(lights.vertices, np.float64).mean(-2).reshape(-1, 3)
    else:
        pos = np.asarray(lights.position, np.float64).reshape(-1, 3)
    d = float(np.median(np.linalg.norm(pos, axis=-1)))
    return d if np.isfinite(d) and d > 0 else 1.0


def search_grid(scene: Scene, valid=None) -> tuple[Scene, object, int]:
    """The scene (and ``valid``) the search evaluates its residuals on: block-averaged by the
    factor that brings the longer side to about :data:`SEARCH_SIDE` pixels (the intrinsics
    scaled with it, :func:`sfs_jax.preprocess.downsample`), or a smaller factor where that left
    fewer than :data:`SEARCH_MIN_PIXELS` mask pixels.  Returns (scene, valid, factor)."""
    factor = max(1, round(max(scene.shape) / SEARCH_SIDE))
    while factor > 1 and int(block_all(scene.mask, factor).sum()) < SEARCH_MIN_PIXELS:
        factor -= 1
    if factor == 1:
        return scene, valid, 1
    coarse = downsample(dataclasses.replace(scene, valid=None if valid is None else np.asarray(valid, bool)), factor)
    return coarse, coarse.valid, factor


def estimate_working_distance(scene: Scene, lights, valid=None) -> dict:
    """The median depth z₀ that minimises :func:`least_squares_residual`, searched on a log grid
    around the lights' distance from the camera (on the coarser grid of :func:`search_grid`)
    and refined by a parabola through the best three points (in log z₀).  Returns
    ``{'value', 'source': 'estimated', 'residual', 'grid', 'search_factor'}``."""
    scene, valid, factor = search_grid(scene, valid)
    unit = _light_distance(scene, lights)
    octaves = np.arange(SEARCH_OCTAVES[0], SEARCH_OCTAVES[1] + 1e-9, SEARCH_STEP)
    zs = unit * 2.0**octaves
    res = np.array([least_squares_residual(scene, lights, float(z), valid) for z in zs])
    res = np.where(np.isfinite(res), res, np.inf)
    i = int(np.argmin(res))
    x = np.log2(zs)
    best = x[i]
    if 0 < i < len(zs) - 1 and np.all(np.isfinite(res[i - 1 : i + 2])):
        y0, y1, y2 = res[i - 1 : i + 2]
        den = y0 - 2.0 * y1 + y2
        if den > 0:
            best = x[i] + 0.5 * SEARCH_STEP * (y0 - y2) / den
    return {
        "value": float(2.0**best),
        "source": "estimated",
        "residual": float(res[i]),
        "grid": [float(zs[0]), float(zs[-1])],
        "search_factor": factor,
    }


def working_distance(scene: Scene, cfg, lights, valid=None) -> dict:
    """The start's working distance, ``{'value': z₀, 'source': ...}`` (see the module docstring)."""
    if cfg.fit.init_depth:
        return {"value": float(cfg.fit.init_depth), "source": "config", "key": "fit.init_depth"}
    if cfg.data.working_distance:
        return {"value": float(cfg.data.working_distance), "source": "config", "key": "data.working_distance"}
    if scene.camera.orthographic:
        # depth is known only up to a shift: put the object two fields of view away, so that
        # any relief the image can show stays at z > 0 (log depth needs it)
        h, w = scene.shape
        return {"value": 2.0 * float(scene.camera.scale) * max(h, w), "source": "orthographic (no scale)"}
    if not observes_scale(scene, lights):
        return {"value": 1.0, "source": "default (directional lights do not observe the scale)"}
    return estimate_working_distance(scene, lights, valid)
