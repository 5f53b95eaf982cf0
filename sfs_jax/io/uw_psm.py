"""Photometric-stereo images from S. Seitz's University of Washington vision course.

Layout (folder ``path``): ``OBJECT.txt`` (first line the image count, then one image path per
line, the object's mask last), ``OBJECT/OBJECT.N.tga`` (24-bit TGA), ``OBJECT/OBJECT.mask.tga``,
``lights.txt`` (first line the count, then one direction per line, in the x right, y up,
z towards the camera frame; calibrated from ``chrome``).  The paths in ``OBJECT.txt`` start with
the course's ``psmImages/`` folder, which is resolved against ``path``.  Lights and normals are
returned in the OpenCV camera frame; the camera is orthographic, lights directional of unit
intensity (the files give none).  ``gray`` is a matte sphere: its ground-truth normals come from
the circle fitted to its mask (:func:`sphere_normals_from_mask`).
"""

from __future__ import annotations

from pathlib import Path, PurePosixPath

import numpy as np

from ..calibration import fit_circle_to_mask, sphere_normals_from_mask
from ..model.camera import OrthographicCamera
from ..model.lights import DirectionalLight, stack
from ..scene import DataError, Scene, Truth
from ._common import (
    read_mask,
    read_matrix,
    require_file,
    stack_images,
    unit_directions,
    y_up_to_opencv,
)
from .images import apply_response, raw_valid, read_image

__all__ = ["load_uw_psm", "read_uw_lights", "sphere_normals_from_mask", "SPHERES"]

SPHERES = ("gray", "chrome")


def _resolve(root: Path, listed: str) -> Path:
    """A listed path, relative to ``root``, dropping leading folders the copy doesn't have."""
    parts = PurePosixPath(listed.replace("\\", "/")).parts
    for i in range(len(parts)):
        p = root.joinpath(*parts[i:])
        if p.is_file():
            return p
    raise DataError(f"image {listed!r} listed in {root} not found (tried under {root}); check the folder")


def _counted_list(path: Path, what: str) -> tuple[list[str], int]:
    lines = [ln.strip() for ln in require_file(path, what).read_text().splitlines() if ln.strip()]
    try:
        n = int(lines[0])
    except (IndexError, ValueError) as e:
        raise DataError(f"{what} {path} must start with the number of images") from e
    return lines[1:], n


def read_uw_lights(path) -> np.ndarray:
    """Unit light directions (K, 3) from a UW ``lights.txt``, in the OpenCV camera frame."""
    path = Path(path)
    lines, n = _counted_list(path, "UW light file")
    dirs = read_matrix(path, 3, "UW light file", skiprows=1)
    if len(dirs) != n:
        raise DataError(f"{path} says {n} lights but lists {len(dirs)}: fix the first line or the list")
    return y_up_to_opencv(unit_directions(dirs, path))


def load_uw_psm(
    path,
    object: str = "cat",
    lights_file: str = "lights.txt",
    gamma=None,
    response=None,
    saturation: float | None = None,
) -> Scene:
    """Load one object (``gray``, ``chrome``, ``cat``, ``owl``, ...) of the UW set as a :class:`Scene`.

    gamma, response: the camera response to undo (:func:`sfs_jax.io.images.linearize`), after
    ``saturation`` (raw values ≥ it, any channel, carry no residual) is marked on the raw values."""
    root = Path(path)
    if not root.is_dir():
        raise DataError(f"UW photometric-stereo folder {root} not found: give the folder holding {object}.txt")
    listing = root / f"{object}.txt"
    entries, n = _counted_list(listing, "UW image list")
    if len(entries) not in (n, n + 1):
        raise DataError(f"{listing} says {n} images but lists {len(entries)} paths (n images, then the mask)")
    image_paths = [_resolve(root, e) for e in entries[:n]]
    mask_path = _resolve(root, entries[n]) if len(entries) == n + 1 else root / object / f"{object}.mask.tga"

    dirs = read_uw_lights(root / lights_file)
    if len(dirs) != n:
        raise DataError(
            f"{root / lights_file} has {len(dirs)} lights but {listing} lists {n} images: give one light per image"
        )
    images = stack_images([read_image(p) for p in image_paths], image_paths)
    valid = raw_valid(images, saturation)
    images = apply_response(images, gamma, response, f"UW images of {object} in {root}")
    h, w = images.shape[1:3]
    mask = read_mask(mask_path, (h, w))
    normals, meta = None, {}
    if object == "gray":
        normals = sphere_normals_from_mask(mask).astype(np.float32)
        meta["sphere_circle"] = fit_circle_to_mask(mask)
    scene = Scene(
        images=images,
        mask=mask,
        camera=OrthographicCamera(1.0, (w - 1) / 2.0, (h - 1) / 2.0),
        lights=stack([DirectionalLight(d) for d in dirs]),
        valid=valid,
        truth=None if normals is None else Truth(normals=normals),
        name=object,
        meta={
            "source": "UW PSM (Seitz)",
            "path": str(root),
            "filenames": [str(p) for p in image_paths],
            "frame": "OpenCV (converted from x right, y up, z towards the camera)",
            "gamma": gamma,
            "response": None if response is None else "table",
            **meta,
        },
    )
    return scene.validate()
