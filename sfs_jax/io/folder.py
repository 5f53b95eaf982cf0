"""A plain folder of images plus a YAML or JSON light file.

Images: PNG (8 or 16 bit), TIFF (integer or float), Radiance HDR, OpenEXR (extra ``[exr]``),
camera RAW/DNG (extra ``[raw]``), JPEG, TGA (:mod:`sfs_jax.io.formats`).  The light file
(``lights.yaml``, ``lights.yml`` or ``lights.json`` in the folder, or the ``light_file``
argument) says everything else; every key but ``lights`` is optional::

    images: [img_00.png, img_01.png]   # default: the image files of the folder, sorted by name
                                       # (not the mask or dark image)
    mask: mask.png                     # a mask image (white = object), "auto" or "none" (every
                                       # pixel); default: mask.png if there is one, else "auto"
                                       # with a notice (the config's data.mask overrides this)
    dark: dark.png                     # ambient / dark frame, subtracted from every image
    gamma: 2.2                         # or "srgb": files store I^(1/gamma); I = c^gamma
    response: [0.0, 0.1, ..., 1.0]     # or a text file: tabulated inverse response (N,) or (N, C)
                                       # (the config's data.gamma/data.response is used where the
                                       # file gives neither; if both give one, they must agree)
    saturation: 0.98                   # raw values >= this (any channel) carry no residual (valid)
    frame: opencv                      # frame of the vectors below: "opencv" (x right, y down,
                                       # z forward) or "y_up" (x right, y up, z towards the camera,
                                       # as DiLiGenT and the UW data)
    camera:                            # default: orthographic, scale 1, centred
      model: pinhole                   # or orthographic (keys scale, cx, cy)
      fx: 800.0                        # or K: [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
      fy: 800.0
      cx: 31.5
      cy: 31.5
      distortion: {k1: 0.0, k2: 0.0, p1: 0.0, p2: 0.0, k3: 0.0}   # or OpenCV's list [k1, k2, p1,
                                       # p2[, k3[, k4, k5, k6]]] (k4..k6: the rational model)
    camera: calib.yaml                 # ... or an intrinsics file (in the folder): K as 3×3 text,
                                       # OpenCV FileStorage .yaml/.yml/.xml, COLMAP cameras.txt
                                       # (sfs_jax.io.intrinsics); its image size must be the images'
    camera: {file: cameras.txt, camera_id: 2}   # ... the COLMAP camera of that id
    lights:                            # one entry per image, in image order
      - direction: [0.0, 0.0, -1.0]    # a directional light (unit vector towards the light) ...
        intensity: 1.0                 # scalar; or [r, g, b]: each image is divided by it
      - position: [0.1, 0.0, 0.0]      # ... or a point light (scene units, camera frame)
        intensity: 1.0
        attenuation: [0.0, 0.0, 1.0]   # att(r) = a + b r + c r^2 (default: the physical r^2)
        axis: [0.0, 0.0, 1.0]          # spotlight axis S, with
        falloff: 2.0                   # exponent e of f = max(-l.S, 0)^e (default 0: isotropic)
        radius: 0.0                    # spherical emitter radius R: if any light has R > 0, all
                                       # are SphereLights (R = 0 is the point light)

All lights of one file are of one kind (all ``direction`` or all ``position``); there must be as
many lights as images.  Processing order: read → valid = raw < saturation → linearise (gamma or
response) → subtract the linearised dark image (clipped at 0) → divide by RGB intensities.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import yaml

from ..model.camera import OrthographicCamera, PinholeCamera
from ..model.lights import DirectionalLight, PointLight, PowerFalloff, SphereLight, stack
from ..preprocess import auto_mask
from ..scene import DataError, Scene
from ._common import (
    read_mask,
    require_file,
    stack_images,
    unit_directions,
    y_up_to_opencv,
)
from .formats import IMAGE_SUFFIXES
from .images import apply_response, raw_valid, read_image, read_response_table
from .intrinsics import check_image_size, distortion_from_list, distortion_from_mapping, read_intrinsics

__all__ = ["load_folder", "read_light_file", "IMAGE_SUFFIXES"]

LIGHT_FILES = ("lights.yaml", "lights.yml", "lights.json")
log = logging.getLogger("sfs_jax")
_LIGHT_KEYS = {"image", "direction", "position", "intensity", "attenuation", "axis", "falloff", "radius"}


def read_light_file(path) -> dict:
    """Parse a YAML or JSON light file into a dict (see the module docstring for the schema)."""
    path = require_file(path, "light file")
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise DataError(f"light file {path} is not UTF-8 text: give it as YAML or JSON text") from None
    try:
        if path.suffix.lower() == ".json":
            cfg = json.loads(text)
        else:
            cfg = yaml.safe_load(text)
    except Exception as e:  # yaml and json raise their own error types
        first = " ".join(str(e).split())  # their messages span lines: one line, with the position
        raise DataError(f"cannot parse light file {path}: {first}; fix its syntax") from None
    if not isinstance(cfg, dict) or "lights" not in cfg:
        raise DataError(f"light file {path} must be a mapping with a 'lights' list (see sfs_jax.io.folder)")
    if not isinstance(cfg["lights"], list) or not cfg["lights"]:
        raise DataError(f"light file {path}: 'lights' must be a non-empty list, one entry per image")
    return cfg


def _vec(entry, key, where, n=3):
    try:
        v = np.asarray(entry[key], np.float64).reshape(-1)
    except (TypeError, ValueError) as e:
        raise DataError(f"{where}: '{key}' must be a list of {n} numbers, got {entry[key]!r}") from e
    if v.size != n or not np.isfinite(v).all():
        raise DataError(f"{where}: '{key}' must be {n} finite numbers, got {entry[key]!r}")
    return v


def _numbers(entry, key, where, default):
    """``entry[key]`` (or ``default``) as a float64 vector, or a one-line DataError naming it."""
    value = entry.get(key, default)
    try:
        return np.asarray(value, np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise DataError(f"{where}: '{key}' must be a number (or a list of numbers), got {value!r}") from None


def _frame_converter(frame, source):
    if frame in (None, "opencv"):
        return lambda v: np.asarray(v, np.float64)
    if frame == "y_up":
        return y_up_to_opencv
    raise DataError(f"{source}: 'frame' must be 'opencv' or 'y_up', got {frame!r}")


def _build_lights(entries, frame, source):
    """The stacked light module, per-image RGB intensities to divide by (or None), and radii."""
    conv = _frame_converter(frame, source)
    for i, e in enumerate(entries):
        if not isinstance(e, dict):
            raise DataError(f"{source}: light {i} must be a mapping, got {e!r}")
        unknown = set(e) - _LIGHT_KEYS
        if unknown:
            raise DataError(f"{source}: light {i} has unknown keys {sorted(unknown)}; allowed: {sorted(_LIGHT_KEYS)}")
    kinds = {("direction" in e, "position" in e) for e in entries}
    if kinds == {(True, False)}:
        directional = True
    elif kinds == {(False, True)}:
        directional = False
    else:
        raise DataError(f"{source}: every light needs exactly one of 'direction' or 'position', all of one kind")

    scalar, rgb = [], []
    for i, e in enumerate(entries):
        val = _numbers(e, "intensity", f"{source} light {i}", 1.0)
        if not np.isfinite(val).all() or np.any(val <= 0):
            raise DataError(f"{source}: light {i} intensity must be > 0, got {e.get('intensity')!r}")
        scalar.append(float(val[0]) if val.size == 1 else 1.0)
        rgb.append(val if val.size > 1 else None)
    if any(r is not None for r in rgb) and any(r is None for r in rgb):
        raise DataError(f"{source}: give every light a scalar intensity or every light an [r, g, b] one, not a mix")
    channel_intensity = np.stack(rgb) if rgb[0] is not None else None
    radii = np.array([_numbers(e, "radius", f"{source} light {i}", 0.0)[0] for i, e in enumerate(entries)])
    if not np.all(np.isfinite(radii) & (radii >= 0)):
        raise DataError(f"{source}: light radii must be finite and >= 0, got {radii.tolist()}")

    if directional:
        dirs = unit_directions(
            np.stack([_vec(e, "direction", f"{source} light {i}") for i, e in enumerate(entries)]), source
        )
        lights = [DirectionalLight(d, s) for d, s in zip(conv(dirs), scalar)]
        return stack(lights), channel_intensity, radii

    spot = any("axis" in e or "falloff" in e for e in entries)
    lights = []
    for i, e in enumerate(entries):
        where = f"{source} light {i}"
        att = _vec(e, "attenuation", where) if "attenuation" in e else np.array([0.0, 0.0, 1.0])
        falloff = None
        if spot:
            axis = conv(_vec(e, "axis", where)) if "axis" in e else np.array([0.0, 0.0, 1.0])
            if np.linalg.norm(axis) < 1e-8:
                raise DataError(f"{where}: 'axis' must be a non-zero vector")
            exponent = float(_numbers(e, "falloff", where, 0.0)[0])
            if not exponent >= 0:
                raise DataError(f"{where}: 'falloff' exponent must be >= 0, got {exponent}")
            falloff = PowerFalloff(axis / np.linalg.norm(axis), exponent)
        position = conv(_vec(e, "position", where))
        if np.any(radii > 0):  # one kind per rig: R = 0 is the point light of the same family
            lights.append(SphereLight(position, radii[i], scalar[i], att, falloff))
        else:
            lights.append(PointLight(position, scalar[i], att, falloff))
    return stack(lights), channel_intensity, radii


def _local(name, folder: Path) -> Path:
    """A config's path: as given (relative to the working folder) where that file exists, else in ``folder``."""
    p = Path(name)
    return p.resolve() if p.is_file() else folder / p


def _camera_file(cam: dict, folder: Path, h, w, source):
    """The pinhole camera of an intrinsics file (sfs_jax.io.intrinsics), checked against the image size."""
    extra = sorted(set(cam) - {"file", "camera_id"})
    if extra:
        raise DataError(f"{source}: camera with 'file' takes only 'camera_id' besides, not {extra}")
    intrinsics = read_intrinsics(folder / cam["file"], cam.get("camera_id"))
    check_image_size(intrinsics, h, w)
    return intrinsics.camera()


def _camera(cfg, h, w, source, folder: Path, intrinsics=None):
    cam = cfg.get("camera")
    if intrinsics is not None:
        if cam is not None:
            raise DataError(
                f"data.intrinsics {str(intrinsics)!r} and the 'camera' of {source} both give the camera: remove one"
            )
        cam = {"file": str(_local(intrinsics, folder))}
    cam = {"file": cam} if isinstance(cam, str) else (cam or {})
    if not isinstance(cam, dict):
        raise DataError(f"{source}: 'camera' must be a mapping or an intrinsics file name, got {cam!r}")
    if "file" in cam:
        return _camera_file(cam, folder, h, w, source)
    model = cam.get("model", "pinhole" if ("fx" in cam or "K" in cam) else "orthographic")
    try:
        if model == "orthographic":
            return OrthographicCamera(cam.get("scale", 1.0), cam.get("cx", (w - 1) / 2.0), cam.get("cy", (h - 1) / 2.0))
        if model != "pinhole":
            raise DataError(f"{source}: camera model must be 'pinhole' or 'orthographic', got {model!r}")
        if "K" in cam:
            K = np.asarray(cam["K"], np.float64)
            if K.shape != (3, 3):
                raise DataError(f"{source}: camera K must be 3×3, got shape {K.shape}")
            fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        else:
            fx, fy, cx, cy = (
                cam["fx"],
                cam.get("fy", cam["fx"]),
                cam.get("cx", (w - 1) / 2.0),
                cam.get("cy", (h - 1) / 2.0),
            )
        dist = cam.get("distortion")
        if isinstance(dist, dict):
            dist = distortion_from_mapping(dist, f"{source} camera.distortion")
        elif dist is not None:
            dist = distortion_from_list(dist, f"{source} camera.distortion")
        return PinholeCamera(fx, fy, cx, cy, dist)
    except (KeyError, TypeError, ValueError) as e:
        if isinstance(e, DataError):
            raise
        raise DataError(f"{source}: bad camera entry {cam!r}: {e}") from e


def _image_list(folder: Path, cfg, entries, exclude) -> list[Path]:
    if "images" in cfg:
        names = cfg["images"]
    elif all("image" in e for e in entries):
        names = [e["image"] for e in entries]
    else:
        names = sorted(p.name for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.name not in exclude)
    return [folder / n for n in names]


def _same_response(a, b) -> bool:
    if isinstance(a, str) or isinstance(b, str):
        return isinstance(a, str) and isinstance(b, str) and a.lower() == b.lower()
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return a.shape == b.shape and bool(np.allclose(a, b, rtol=1e-9, atol=1e-12))


def _camera_response(cfg, light_file, folder, gamma, response, response_source):
    """The response to undo: the light file's ``gamma``/``response``, or the caller's (the config's
    ``data.gamma``/``data.response``) where the file gives none; both given must agree."""
    file_gamma, file_response = cfg.get("gamma"), cfg.get("response")
    if isinstance(file_response, str):
        file_response = read_response_table(require_file(folder / file_response, "response table"))
    elif file_response is not None:
        file_response = np.asarray(file_response, np.float64)
    if gamma is None and response is None:
        return file_gamma, file_response
    if file_gamma is None and file_response is None:
        return gamma, response
    given = f"data.gamma {gamma!r}" if gamma is not None else f"data.response {response_source or 'table'}"
    in_file = f"gamma {file_gamma!r}" if file_gamma is not None else f"response {cfg.get('response')!r}"
    same = (gamma is not None and file_gamma is not None and _same_response(gamma, file_gamma)) or (
        response is not None and file_response is not None and _same_response(response, file_response)
    )
    if not same:
        raise DataError(
            f"{given} in the config disagrees with {in_file} in {light_file}: the response would be "
            "undone with the wrong curve; remove one of them (or make them equal)"
        )
    return gamma, response


def _mask(spec, folder: Path, images) -> tuple[np.ndarray, str]:
    """The object mask and where it came from: ``spec`` a mask image, "auto"
    (:func:`sfs_jax.preprocess.auto_mask` of the images) or "none" (every pixel); None: mask.png
    if the folder has one, else the automatic mask, with a one-line notice."""
    h, w = images.shape[1:3]
    if spec is None and (folder / "mask.png").is_file():
        spec = "mask.png"
    if spec == "none":
        return np.ones((h, w), bool), "none"
    if spec == "auto":
        try:
            return auto_mask(images), "auto"
        except DataError as e:
            raise DataError(
                f"{folder}: mask: auto found no object standing out of the images; give a mask image "
                "(data.mask: PATH) or data.mask: none"
            ) from e
    if spec is not None:
        return read_mask(folder / spec, (h, w)), str(spec)
    how = "give mask.png (white = object) or data.mask: PATH, or data.mask: auto or none to choose this"
    try:
        mask = auto_mask(images)
    except DataError:  # no object against a background (e.g. uniform images): every pixel
        log.warning(f"{folder}: no mask file, and no object stands out of the images: fitting every pixel; {how}")
        return np.ones((h, w), bool), "none (no mask file; auto found no object)"
    log.warning(
        f"{folder}: no mask file; computed one from the images (auto_mask: {int(mask.sum())} of {h * w} pixels); {how}"
    )
    return mask, "auto (no mask file)"


def load_folder(
    path,
    light_file=None,
    name: str | None = None,
    gamma=None,
    response=None,
    response_source=None,
    saturation: float | None = None,
    mask: str | None = None,
    intrinsics=None,
) -> Scene:
    """Load a folder of images described by a light file (schema in the module docstring).

    gamma, response: the camera response (the config's ``data.gamma``/``data.response``), used
    where the light file gives none; if both give one they must agree (else a DataError).
    ``response_source`` names the table's file in messages.  saturation: the config's
    ``data.saturation``, applied to the raw values as well as the light file's.  mask: the
    config's ``data.mask`` (a mask image, "auto" or "none"), which overrides the light file's.
    intrinsics: the config's ``data.intrinsics``, an intrinsics file (relative to the working
    folder, or else to the folder) used where the light file has no ``camera``."""
    folder = Path(path)
    if not folder.is_dir():
        raise DataError(f"image folder {folder} not found")
    if light_file is None:
        found = [folder / f for f in LIGHT_FILES if (folder / f).is_file()]
        if not found:
            raise DataError(f"no light file in {folder}: add one of {LIGHT_FILES} (schema: sfs_jax.io.folder)")
        light_file = found[0]
    light_file = Path(light_file)
    cfg = read_light_file(light_file)
    entries = cfg["lights"]
    if mask not in (None, "auto", "none"):
        mask = str(_local(mask, folder))
    mask_spec = mask if mask is not None else cfg.get("mask")
    if mask_spec is not None and not isinstance(mask_spec, str):
        raise DataError(f"{light_file}: 'mask' must be a mask image's name, 'auto' or 'none', got {mask_spec!r}")
    dark_name = cfg.get("dark")
    mask_path = folder / mask_spec if mask_spec not in (None, "auto", "none") else None
    mask_file = mask_path.name if mask_path is not None and mask_path.parent.resolve() == folder.resolve() else None
    paths = _image_list(folder, cfg, entries, {"mask.png", mask_file, dark_name, light_file.name})
    if len(paths) != len(entries):
        raise DataError(
            f"{light_file} lists {len(entries)} lights but there are {len(paths)} images "
            f"({[p.name for p in paths][:5]}...): give one light per image"
        )
    lights, channel_intensity, radii = _build_lights(entries, cfg.get("frame"), light_file)

    gamma, response = _camera_response(cfg, light_file, folder, gamma, response, response_source)
    raw = stack_images([read_image(require_file(p, "image")) for p in paths], paths)
    h, w = raw.shape[1:3]
    valid = None
    for sat in (cfg.get("saturation"), saturation):  # the light file's and the config's: both apply
        if sat is not None:
            below = raw_valid(raw, float(sat))
            valid = below if valid is None else valid & below

    images = apply_response(
        raw, gamma, response, f"images of {folder} (response from {light_file} or data.gamma/response)"
    )
    if dark_name is not None:
        dark_path = require_file(folder / dark_name, "dark image")
        dark = apply_response(read_image(dark_path), gamma, response, f"dark image {dark_path}")
        if dark.shape != images.shape[1:]:
            raise DataError(f"dark image {dark_path} has shape {dark.shape}, the images {images.shape[1:]}")
        images = np.clip(images - dark[None], 0.0, None)
    if channel_intensity is not None:
        if images.ndim != 4 or images.shape[-1] != channel_intensity.shape[1]:
            raise DataError(
                f"{light_file}: intensities have {channel_intensity.shape[1]} channels, "
                f"the images shape {images.shape[1:]}"
            )
        images = images / channel_intensity[:, None, None, :]

    mask, mask_source = _mask(mask_spec, folder, images)
    scene = Scene(
        images=images.astype(np.float32),
        mask=mask,
        camera=_camera(cfg, h, w, light_file, folder, intrinsics),
        lights=lights,
        valid=valid,
        name=name or folder.name,
        meta={
            "source": "folder",
            "path": str(folder),
            "filenames": [p.name for p in paths],
            "light_radii": radii,
            "channel_intensity": channel_intensity,
            "gamma": gamma,
            "response": None if response is None else "table",
            "mask": mask_source,
        },
    )
    return scene.validate()
