"""Scenes rendered by Mitsuba 3, an independent renderer: one folder per scene, laid out as below.

A scene folder holds ``scene.json`` (camera, lights, BSDF), ``images.npy`` (K, H, W[, 3]),
``mask.npy`` and ground truth: ``depth.npy``, ``normal.npy``, ``albedo.npy``, ``shadow.npy``
(K, H, W), ``coverage.npy``.  The data use the OpenGL camera frame (x right, y up, z towards the
camera); everything here is returned in the OpenCV frame (x right, y down, z forward), which is
``diag(1, -1, -1)`` times the OpenGL one: normals, light positions (world → camera with
``world_to_cam``, then flipped) and spot axes.  Depth (the camera-z distance) is the same in both.

Radiometry: a Lambertian pixel is ``rho/pi · I · f(θ) · max(n·l, 0)/r²`` (I the radiant intensity
in W/sr).  The loader folds the 1/π into the **light intensity** (I/π), so ``Scene.truth.albedo`` stays
Mitsuba's reflectance rho in [0, 1] and rendering the true depth, albedo and lights with
:func:`sfs_jax.model.render.render` reproduces the images.  ``meta['intensity_scale']`` records the 1/π.
The true maps are returned as ``Scene.truth`` (metrics and checks only: a capture has none).

Emitters: ``point`` → :class:`~sfs_jax.model.lights.PointLight`; ``spot`` → a point light with
:class:`~sfs_jax.model.lights.BeamFalloff` (``profile='mitsuba'``: 1 up to the beam width, linear in θ
to 0 at the cutoff); ``sphere`` (radius R, radiance I/(πR²), the far field of a point light of
intensity I) → :class:`~sfs_jax.model.lights.SphereLight`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..model import lights as L
from ..model.camera import PinholeCamera
from ..model.lights import BeamFalloff, PointLight, stack
from ..model.reflectance import Material
from ..scene import DataError, Scene, Truth
from ._common import require_file, y_up_to_opencv
from .images import apply_response, raw_valid

__all__ = ["load_mitsuba", "GL_TO_CV"]

GL_TO_CV = np.diag([1.0, -1.0, -1.0])
"""OpenGL camera frame (x right, y up, z back) to OpenCV (x right, y down, z forward)."""

CHANNELS = ("mean", "rgb")


def _load_npy(folder: Path, name: str, required: bool = True, fix: str = "re-run render_mitsuba.py for this scene"):
    path = folder / name
    if not path.is_file():
        if required:
            raise DataError(f"{path} not found: a Mitsuba scene folder needs {name}; {fix}")
        return None
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError) as e:
        raise DataError(f"cannot read {path} as a .npy array: {e}; {fix}") from e


def _read_json(path: Path) -> dict:
    require_file(path, "Mitsuba scene description")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(f"{path} is not valid JSON: {e}; re-export the scene") from e


def _field(d: dict, key: str, where: str):
    if key not in d:
        raise DataError(
            f"{where} has no '{key}' field; scene.json gives the camera, the lights and the BSDF (see the sfs_jax.io.mitsuba docstring)"
        )
    return d[key]


def _camera(J: dict, shape, path: Path) -> tuple[PinholeCamera, np.ndarray]:
    c = _field(J, "camera", str(path))
    model = c.get("model", "pinhole")
    if model != "pinhole":
        raise DataError(f"{path}: camera model {model!r} is not supported; only 'pinhole' scenes load")
    h, w = shape
    if (c.get("height", h), c.get("width", w)) != (h, w):
        raise DataError(
            f"{path}: camera is {c.get('width')}x{c.get('height')} but images.npy is {w}x{h}; "
            "the files come from different renders"
        )
    cam = PinholeCamera(*(float(_field(c, k, f"{path} camera")) for k in ("fx", "fy", "cx", "cy")))
    w2c = np.asarray(_field(c, "world_to_cam", f"{path} camera"), np.float64)
    if w2c.shape != (4, 4):
        raise DataError(f"{path}: camera.world_to_cam must be a 4x4 matrix, got shape {w2c.shape}")
    return cam, w2c


def _white(light: dict, path: Path, k: int) -> float:
    col = np.asarray(light.get("color", [1.0, 1.0, 1.0]), np.float64).ravel()
    if not np.allclose(col, col[0]):
        raise DataError(
            f"{path}: light {k} has colour {col.tolist()}; coloured lights are not supported "
            "(give white lights or scale the images per channel)"
        )
    return float(col[0])


def _lights(J: dict, w2c: np.ndarray, path: Path, point_lights: bool):
    """Mitsuba emitters → one stacked light module in the OpenCV camera frame (intensity I/π)."""
    entries = _field(J, "lights", str(path))
    if not entries:
        raise DataError(f"{path}: the 'lights' list is empty; one light per image is needed")
    R, t = w2c[:3, :3], w2c[:3, 3]
    kinds = {e.get("type") for e in entries}
    if len(kinds) > 1:
        raise DataError(f"{path}: lights of several types {sorted(map(str, kinds))}; a scene must use one type")
    kind = kinds.pop()
    out = []
    for k, e in enumerate(entries):
        where = f"{path} lights[{k}]"
        pos = GL_TO_CV @ (R @ np.asarray(_field(e, "position_world", where), np.float64) + t)
        inten = float(_field(e, "intensity", where)) * _white(e, path, k) / np.pi
        if kind == "point" or (kind == "sphere" and point_lights):
            out.append(PointLight(pos, inten))
        elif kind == "spot":
            axis = GL_TO_CV @ (R @ np.asarray(_field(e, "direction_world", where), np.float64))
            beam = np.radians(float(_field(e, "beam_width_deg", where)))
            cutoff = np.radians(float(_field(e, "cutoff_deg", where)))
            if not 0 <= beam < cutoff:
                raise DataError(
                    f"{where}: beam width {np.degrees(beam)}° must be below the cutoff {np.degrees(cutoff)}°"
                )
            out.append(PointLight(pos, inten, falloff=BeamFalloff(axis, beam, cutoff, profile="mitsuba")))
        elif kind == "sphere":
            if not hasattr(L, "SphereLight"):
                raise DataError(
                    f"{path}: sphere emitters need sfs_jax.model.lights.SphereLight, which this version lacks; "
                    "load with point_lights=True to model them as point lights"
                )
            out.append(L.SphereLight(position=pos, radius=float(_field(e, "radius", where)), intensity=inten))
        else:
            raise DataError(f"{where}: emitter type {kind!r} is not supported (point, spot, sphere)")
    return stack(out), kind


def _to_channels(a: np.ndarray, channels: str, name: str, path: Path, grey_ndim: int):
    """Grey arrays pass through; colour ones (last axis 3) are averaged (``'mean'``) or kept."""
    if a.ndim == grey_ndim:
        if channels == "rgb":
            raise DataError(f"{path / name} is single-channel (shape {a.shape}); load this scene with channels='mean'")
        return a
    if a.ndim != grey_ndim + 1 or a.shape[-1] != 3:
        raise DataError(
            f"{path / name} has shape {a.shape}; expected {grey_ndim} axes, or {grey_ndim + 1} with 3 channels last"
        )
    return a.mean(-1) if channels == "mean" else a


def load_mitsuba(
    path,
    channels: str = "mean",
    use_shadow_mask: bool = False,
    full_coverage_only: bool = False,
    point_lights: bool = False,
    gamma=None,
    response=None,
    saturation: float | None = None,
) -> Scene:
    """Load one Mitsuba scene folder as a validated :class:`~sfs_jax.scene.Scene` (OpenCV frame).

    Parameters
    ----------
    path : folder with ``scene.json`` and the ``.npy`` files.
    channels : ``'mean'`` (grey; the channel mean of colour data, exact for white lights and a
        direct integrator since images are linear in albedo) or ``'rgb'`` (keep 3 channels).
    use_shadow_mask : ground truth as an input, for forward-model checks only: leave pixels
        whose light centre is occluded (the renderer's ``shadow.npy``) out of ``valid``.  Off by
        default: a capture has no shadow map, and the fit finds shadows in the images (the
        robust loss, ``fit.shadow_threshold``).
    full_coverage_only : ground truth as an input, likewise: leave silhouette pixels (the
        renderer's ``coverage.npy`` < 1, where the pixel mixes object and background) out of
        ``valid``.  Off by default.
    Either option is recorded in ``meta['truth_inputs']`` (and so in ``report.json``).
    point_lights : load sphere emitters as point lights at their centres (the R = 0 model).
    gamma, response : a camera response to undo (:func:`sfs_jax.io.images.linearize`; the renders
        are linear, so this is for images re-encoded by the user); ``saturation``: values ≥ it
        (any channel, before the response is undone) are left out of ``valid``.

    ``valid`` = mask [& ~shadow] [& coverage == 1] [& unsaturated].  ``Scene.truth``: ``depth``
    (camera z), ``normals`` (OpenCV frame, facing the camera), ``albedo`` (rho), ``visibility``
    (1 − shadow), ``coverage`` and ``material`` (Lambertian with that albedo), each where its
    file exists.
    """
    if channels not in CHANNELS:
        raise InputError(f"channels must be one of {CHANNELS}, got {channels!r}")
    folder = Path(path)
    if not folder.is_dir():
        raise DataError(
            f"Mitsuba scene folder {folder} not found; pass a folder holding scene.json and images.npy "
            "(e.g. ../shared/data/mitsuba_dev/sphere_point_diffuse)"
        )
    J = _read_json(folder / "scene.json")
    images = _load_npy(folder, "images.npy").astype(np.float32)
    unsaturated = None
    if images.ndim in (3, 4):  # the response is undone per channel, before any channel mean
        unsaturated = raw_valid(images, saturation)
        images = apply_response(images, gamma, response, str(folder / "images.npy"))
    images = _to_channels(images, channels, "images.npy", folder, 3)
    mask = _load_npy(folder, "mask.npy").astype(bool)
    k, h, w = images.shape[:3]
    if mask.shape != (h, w):
        raise DataError(
            f"{folder / 'mask.npy'} has shape {mask.shape}, images.npy is {h}x{w}: the files come from different renders"
        )
    camera, w2c = _camera(J, (h, w), folder / "scene.json")
    lights, kind = _lights(J, w2c, folder / "scene.json", point_lights)
    if len(J["lights"]) != k:
        raise DataError(f"{folder}: images.npy has {k} images but scene.json lists {len(J['lights'])} lights")

    def ground_truth(name, shape):
        a = _load_npy(folder, name, required=False)
        if a is not None and a.shape[: len(shape)] != shape:
            raise DataError(f"{folder / name} has shape {a.shape}, expected leading axes {shape}")
        return a

    depth = ground_truth("depth.npy", (h, w))
    normals = ground_truth("normal.npy", (h, w, 3))
    albedo = ground_truth("albedo.npy", (h, w))
    shadow = ground_truth("shadow.npy", (k, h, w))
    coverage = ground_truth("coverage.npy", (h, w))
    if normals is not None:
        normals = np.where(mask[..., None], y_up_to_opencv(normals), 0.0).astype(np.float32)
    if albedo is not None:
        albedo = _to_channels(albedo.astype(np.float32), channels, "albedo.npy", folder, 2)

    valid = np.broadcast_to(mask, (k, h, w)).copy()
    truth_inputs = []
    if use_shadow_mask:
        if shadow is None:
            raise DataError(
                f"{folder / 'shadow.npy'} not found; load with use_shadow_mask=False to use every masked pixel"
            )
        valid &= ~shadow.astype(bool)
        truth_inputs.append("shadow.npy (valid)")
    if unsaturated is not None:
        valid &= unsaturated
    if full_coverage_only:
        if coverage is None:
            raise DataError(
                f"{folder / 'coverage.npy'} not found; load with full_coverage_only=False to keep silhouette pixels"
            )
        valid &= (coverage >= 1.0)[None]
        truth_inputs.append("coverage.npy (valid)")

    emitters = J["lights"]
    meta = {
        "generator": "mitsuba",
        "source": str(folder),
        "renderer": f"Mitsuba {J.get('mitsuba_version', '?')} ({J.get('variant', '?')})",
        "light": kind if not point_lights else "point",
        "light_as_rendered": kind,
        "light_radius": float(emitters[0].get("radius", 0.0)),
        "reflectance": J.get("bsdf", {}).get("type", "unknown"),
        "bsdf": J.get("bsdf"),
        "integrator": J.get("integrator", {}).get("type"),
        "spp": J.get("sampling", {}).get("spp"),
        "object": J.get("object", {}).get("kind"),
        "intensity_scale": 1.0 / np.pi,
        "radiometry": "pixel = rho/pi * I * f * max(n.l,0)/r^2; lights carry I/pi, albedo is rho",
        "frame": "OpenCV (converted from Mitsuba's OpenGL camera frame by diag(1,-1,-1))",
        "channels": channels,
        "gamma": gamma,
        "response": None if response is None else "table",
    }
    if truth_inputs:
        meta["truth_inputs"] = truth_inputs
    truth = Truth(
        depth=None if depth is None else depth.astype(np.float32),
        normals=normals,
        albedo=albedo,
        visibility=None if shadow is None else (~shadow.astype(bool)).astype(np.float32),
        coverage=None if coverage is None else coverage.astype(np.float32),
        material=None if albedo is None else Material(albedo),
    )
    scene = Scene(
        images=images,
        mask=mask,
        camera=camera,
        lights=lights,
        valid=valid,
        truth=truth,
        name=str(J.get("name", folder.name)),
        meta=meta,
    )
    return scene.validate()
