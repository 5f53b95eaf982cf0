"""One call for array users: :func:`fit` takes the images, a mask, the lights and a camera as
numpy arrays or the package's objects, checks them at the door, and runs :func:`fit_scene`."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .config import Config, ConfigError, config_from_dict
from .fitting import fit_scene
from .fitting.driver import FitResult
from .model.camera import OrthographicCamera, PinholeCamera
from .model.lights import DirectionalLight, Light, PointLight, stack
from .scene import DataError, Scene

__all__ = ["fit", "as_lights"]

#: the config sections :func:`fit` takes as keyword dictionaries
SECTIONS = ("model", "fit", "loss", "depth_prior")


def as_lights(lights, num_images: int, kind: str = "directional", intensity=1.0) -> Light:
    """``lights`` as one light object with a light per image: a light object as it is, or a
    (K, 3) array of directions towards the lights (``kind="directional"``) or of light
    positions in the camera frame (``kind="point"``), with ``intensity`` (a number or K)."""
    if isinstance(lights, Light):
        return lights
    if kind not in ("directional", "point"):
        raise DataError(f"light kind {kind!r} is not known: give 'directional' (directions) or 'point' (positions)")
    try:
        arr = np.asarray(lights, np.float64)
    except (TypeError, ValueError):
        raise DataError(f"lights must be a light object or a (K, 3) array, got {type(lights).__name__}") from None
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise DataError(
            f"lights must be a (K, 3) array (one {'direction' if kind == 'directional' else 'position'} "
            f"per image), got shape {arr.shape}"
        )
    if arr.shape[0] != num_images:
        raise DataError(f"{num_images} images but {arr.shape[0]} lights: give one light per image")
    if not np.isfinite(arr).all():
        raise DataError("lights contain NaN or Inf: give finite directions or positions")
    inten = np.broadcast_to(np.asarray(intensity, np.float64), (num_images,))
    if not (np.isfinite(inten).all() and (inten > 0).all()):
        raise DataError("light intensities must be finite and > 0")
    if kind == "directional":
        norm = np.linalg.norm(arr, axis=1)
        if (norm < 1e-12).any():
            raise DataError(
                f"light direction {int(np.argmin(norm))} has zero length: give a direction towards the light"
            )
        return DirectionalLight(arr / norm[:, None], inten)
    return stack([PointLight(p, i) for p, i in zip(arr, inten)])


def _default_camera(shape, kind: str):
    h, w = shape
    if kind == "point":
        raise DataError(
            "point lights need a pinhole camera in the lights' units: pass camera=sfs_jax.PinholeCamera(fx, fy, cx, cy)"
        )
    # directional lights: an orthographic view whose unit is one pixel (the image's centre at 0)
    return OrthographicCamera(1.0, (w - 1) / 2.0, (h - 1) / 2.0)


def fit(
    images,
    mask=None,
    *,
    lights,
    camera=None,
    light_kind: str = "directional",
    intensity=1.0,
    log: Callable | None = None,
    **sections,
) -> FitResult:
    """Fit depth, albedo (and what the config frees) to ``images`` (K, H, W) or (K, H, W, C).

    ``mask`` (H, W) bool selects the object (default: every pixel); ``lights`` is a light object
    (:class:`DirectionalLight`, :class:`PointLight`, ... with one light per image) or a (K, 3)
    array of directions towards the lights, or of positions with ``light_kind="point"``;
    ``camera`` a :class:`PinholeCamera` or :class:`OrthographicCamera` (default for directional
    lights: orthographic, one unit per pixel).  The config's sections are keyword
    dictionaries, e.g. ``fit={"max_steps": 50}``, ``model={"reflectance": "blinn_phong"}``;
    the rest is the config's defaults.  Returns the :class:`FitResult`.

    >>> import numpy as np, sfs_jax
    >>> from sfs_jax.synthetic import make_scene
    >>> scene = make_scene(size=32)  # a sphere under 8 near point lights, pinhole camera
    >>> res = sfs_jax.fit(scene.images, scene.mask, lights=np.asarray(scene.lights.position),
    ...                   light_kind="point", camera=scene.camera, fit={"max_steps": 20})
    >>> res.depth.shape, bool(np.isfinite(res.depth[scene.mask]).all())
    ((32, 32), True)
    """
    if isinstance(images, Scene):
        raise DataError("sfs_jax.fit takes arrays; fit a Scene with sfs_jax.fit_scene(scene, config)")
    unknown = sorted(set(sections) - set(SECTIONS))
    if unknown:
        raise ConfigError(
            f"sfs_jax.fit got unknown keyword {unknown[0]!r}: give config sections as "
            f"dictionaries ({', '.join(SECTIONS)}) or one of images, mask, lights, camera, "
            "light_kind, intensity, log"
        )
    try:
        ims = np.asarray(images, np.float32)
    except (TypeError, ValueError):
        raise DataError(
            f"images must be a numeric array (K, H, W) or (K, H, W, C), got {type(images).__name__}"
        ) from None
    if ims.ndim not in (3, 4):
        raise DataError(f"images must be (K, H, W) or (K, H, W, C), got shape {ims.shape}")
    m = np.ones(ims.shape[1:3], bool) if mask is None else np.asarray(mask)
    if m.dtype != bool:
        if not np.isin(m, (0, 1)).all():
            raise DataError("mask must be boolean (or 0/1): True on the object")
        m = m.astype(bool)
    light_obj = as_lights(lights, ims.shape[0], light_kind, intensity)
    if camera is None:
        camera = _default_camera(ims.shape[1:3], "point" if isinstance(light_obj, PointLight) else "directional")
    elif not isinstance(camera, (PinholeCamera, OrthographicCamera)):
        raise DataError(f"camera must be a PinholeCamera or OrthographicCamera, got {type(camera).__name__}")
    scene = Scene(images=ims, mask=m, camera=camera, lights=light_obj, name="arrays").validate()
    cfg: Config = config_from_dict(dict(sections), "sfs_jax.fit")
    return fit_scene(scene, cfg, log=log)
