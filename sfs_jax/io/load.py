"""Scene from a config's ``data`` and ``camera`` sections: one entry point for every format."""

from __future__ import annotations

import logging
from pathlib import Path

from ..memory import check_fits_in_memory, synthetic_peak_bytes
from ..model.camera import OrthographicCamera, PinholeCamera
from ..preprocess import downsample
from ..scene import DataError, Scene
from ..synthetic import default_camera, make_scene
from .diligent import load_diligent
from .folder import load_folder
from .images import read_response_table
from .mitsuba import load_mitsuba
from .uw_psm import load_uw_psm

log = logging.getLogger("sfs_jax")

__all__ = ["load_scene", "camera_from_config"]


def camera_from_config(cam_cfg, size: int, default=None):
    """A camera from the config's ``camera`` section (None when it sets nothing)."""
    c = cam_cfg
    if c.model is None and all(getattr(c, k) is None for k in ("fx", "fy", "cx", "cy", "scale")):
        return default
    centre = (size - 1) / 2.0
    cx = centre if c.cx is None else c.cx
    cy = centre if c.cy is None else c.cy
    if c.model == "orthographic":
        return OrthographicCamera(c.scale or 2.0 / size, cx, cy)
    base_f = float(default.fx) if isinstance(default, PinholeCamera) else 2.0 * size
    fx = c.fx or base_f
    return PinholeCamera(fx, c.fy or fx, cx, cy)


def _response_path(name: str, data_path: Path) -> Path:
    """``data.response`` as given (relative to the working folder), or else relative to ``data.path``."""
    p = Path(name)
    if p.is_file() or p.is_absolute():
        return p
    q = (data_path if data_path.is_dir() else data_path.parent) / p
    if q.is_file():
        return q
    raise DataError(
        f"data.response {name!r} not found (looked in the working folder and in {data_path}): "
        "give the path of the response table"
    )


def load_scene(cfg) -> Scene:
    """The scene a config describes (synthetic, or loaded from ``data.path``), downsampled by
    ``data.downsample``.  For loaded data, ``data.saturation`` marks raw values (before any
    response is undone) in ``Scene.valid``, then ``data.gamma`` or ``data.response`` is undone."""
    d = cfg.data
    if d.format == "synthetic":
        camera = camera_from_config(cfg.camera, d.size, default_camera(d.size))
        check_fits_in_memory(
            synthetic_peak_bytes(d.size, d.size, d.num_lights, d.channels or 1),
            f"rendering a synthetic {d.size}x{d.size} scene with {d.num_lights} lights",
            "lower data.size or data.num_lights",
        )
        scene = make_scene(**d.scene_options(), camera=camera)
    else:
        scene = _load(d)
    if d.downsample > 1:
        scene = downsample(scene, d.downsample)
    if d.format != "synthetic" and scene.mask.all() and not str(scene.meta.get("mask", "")).startswith("none"):
        log.warning(
            f"the mask covers all {scene.mask.size} pixels, so the background is fitted as surface; give a "
            "mask (a mask image, or data.mask: auto for folder captures)"
        )
    return scene.validate()


def _load(d) -> Scene:
    """The scene of a loaded-data section (every format but synthetic), before downsampling."""
    path = Path(d.path)
    if not path.exists():
        raise DataError(f"data.path {str(path)!r} not found: give the folder of the {d.format} data")
    response, response_path = None, None
    if d.response is not None:
        response_path = _response_path(d.response, path)
        response = read_response_table(response_path)
    # saturation is marked on the raw values, then the response is undone (every format)
    cam_response = {"gamma": d.gamma, "response": response, "saturation": d.saturation}
    if d.format == "mitsuba":
        return load_mitsuba(
            path,
            channels=d.channels_mode,
            use_shadow_mask=d.truth_shadow_mask,
            full_coverage_only=d.truth_coverage_mask,
            **cam_response,
        )
    if d.format == "diligent":
        return load_diligent(path, skip=tuple(d.skip), **cam_response)
    if d.format == "uw_psm":
        return load_uw_psm(path, object=d.object, **cam_response)
    if d.format == "folder":
        return load_folder(path, response_source=response_path, mask=d.mask, intrinsics=d.intrinsics, **cam_response)
    raise DataError(f"unknown data.format {d.format!r}")  # pragma: no cover - the config schema forbids it
