"""The DiLiGenT photometric-stereo benchmark (Shi et al., CVPR 2016) and data in its layout.

An object folder holds ``filenames.txt`` (one image per line), ``light_directions.txt`` (one unit
direction per line), ``light_intensities.txt`` (R G B per line), the 16-bit RGB PNG images,
``mask.png`` and the ground truth ``Normal_gt.mat`` (variable ``Normal_gt``, H×W×3) or
``Normal_gt.png`` (RGB = (n + 1)/2).  DiLiGenT's frame is x right, y up, z towards the camera;
lights and normals are returned in the OpenCV camera frame (x right, y down, z forward), so the
normals face the camera with n_z < 0.  Lights are directional, the camera orthographic.

Camera response (``gamma``/``response``, default none: the release calls its images linear):
saturation is marked on the raw values first; then the response is undone and each image divided
by its light's intensity.  ``light_intensities.txt`` is in the files' pixel units (checked on the
ball: the per-light scales of the response calibration follow it with exponent 1.01, not 1/g), so
with ``gamma: g`` each image is divided by intensity^g, which is (c / intensity)^g exactly; with
``srgb`` or a table the intensities are taken as linear.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import scipy.io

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

__all__ = ["load_diligent", "read_diligent_normals"]


def read_diligent_normals(folder, mask) -> np.ndarray | None:
    """Ground-truth normals (H, W, 3) in DiLiGenT's frame from ``Normal_gt.mat`` (or ``.png``),
    zero outside the mask; None if the folder has neither."""
    folder = Path(folder)
    mat, png = folder / "Normal_gt.mat", folder / "Normal_gt.png"
    if mat.is_file():
        try:
            n = np.asarray(scipy.io.loadmat(mat)["Normal_gt"], np.float64)
        except (KeyError, ValueError, OSError) as e:
            raise DataError(f"cannot read variable 'Normal_gt' from {mat}: {e}; re-download the file") from e
    elif png.is_file():
        n = 2.0 * read_image(png).astype(np.float64) - 1.0
    else:
        return None
    if n.shape != tuple(mask.shape) + (3,):
        raise DataError(
            f"ground-truth normals {mat if mat.is_file() else png} have shape {n.shape}, "
            f"expected {tuple(mask.shape) + (3,)}"
        )
    length = np.linalg.norm(n, axis=-1, keepdims=True)
    n = np.where(length > 1e-8, n / np.maximum(length, 1e-8), 0.0)
    return np.where(mask[..., None], n, 0.0)


def _skip_set(skip, names) -> set[int]:
    """Indices to drop: ints are 0-based indices into ``filenames.txt``, strings file names."""
    out = set()
    for s in skip:
        if isinstance(s, str):
            if s not in names:
                raise DataError(f"skip: {s!r} is not in filenames.txt")
            out.add(names.index(s))
        else:
            i = int(s)
            if not 0 <= i < len(names):
                raise DataError(f"skip: index {i} out of range for {len(names)} images (indices are 0-based)")
            out.add(i)
    return out


def load_diligent(
    path,
    skip=(),
    flip_normals: bool = False,
    normalize_intensity: bool = True,
    gamma=None,
    response=None,
    saturation: float | None = None,
) -> Scene:
    """Load a DiLiGenT-layout object folder as a :class:`Scene`.

    path:       the object folder (e.g. ``.../pmsData/ballPNG``)
    skip:       images to leave out, 0-based indices or file names (bear's first 20 are
                corrupt in the release: ``skip=range(20)``)
    flip_normals: mirror the ground-truth normal map top to bottom (rows reversed, n_y negated),
                for releases whose map is stored upside down relative to the images
    normalize_intensity: divide each image by its light's RGB intensity (``light_intensities.txt``)
    gamma, response: the camera response to undo (:func:`sfs_jax.io.images.linearize`; see above)
    saturation: raw values ≥ this (any channel) carry no residual (``Scene.valid``)
    """
    folder = Path(path)
    if not folder.is_dir():
        raise DataError(f"DiLiGenT folder {folder} not found: give the object folder holding filenames.txt")
    names_file = require_file(folder / "filenames.txt", "DiLiGenT image list")
    names = [line.strip() for line in names_file.read_text().splitlines() if line.strip()]
    dirs = read_matrix(folder / "light_directions.txt", 3, "DiLiGenT light directions")
    ints = read_matrix(folder / "light_intensities.txt", 3, "DiLiGenT light intensities")
    for what, table in (("light_directions.txt", dirs), ("light_intensities.txt", ints)):
        if len(table) != len(names):
            raise DataError(
                f"{folder / what} has {len(table)} lines but filenames.txt lists {len(names)} images: "
                "give one light per image"
            )
    if np.any(ints <= 0):
        raise DataError(f"{folder / 'light_intensities.txt'} has non-positive intensities: they must be > 0")
    dirs = unit_directions(dirs, folder / "light_directions.txt")

    drop = _skip_set(skip, names)
    keep = [i for i in range(len(names)) if i not in drop]
    paths = [folder / names[i] for i in keep]
    images = stack_images([read_image(p, expect_16bit=True) for p in paths], paths)
    if images.ndim != 4 or images.shape[-1] != 3:
        raise DataError(f"DiLiGenT images must be RGB; {paths[0]} has shape {images.shape[1:]}")
    valid = raw_valid(images, saturation)
    images = apply_response(images, gamma, response, f"DiLiGenT images in {folder}")
    if normalize_intensity:
        power = gamma is not None and not isinstance(gamma, str)
        scale = ints[keep] ** float(gamma) if power else ints[keep]
        images = images / scale[:, None, None, :].astype(np.float32)

    h, w = images.shape[1:3]
    mask = read_mask(folder / "mask.png", (h, w))
    normals = read_diligent_normals(folder, mask)
    if normals is not None:
        if flip_normals:
            normals = normals[::-1] * np.array([1.0, -1.0, 1.0])
        normals = np.where(mask[..., None], y_up_to_opencv(normals), 0.0).astype(np.float32)

    lights = stack([DirectionalLight(d) for d in y_up_to_opencv(dirs[keep])])
    scene = Scene(
        images=images.astype(np.float32),
        mask=mask,
        camera=OrthographicCamera(1.0, (w - 1) / 2.0, (h - 1) / 2.0),
        lights=lights,
        valid=valid,
        truth=None if normals is None else Truth(normals=normals),
        name=folder.name,
        meta={
            "source": "DiLiGenT",
            "path": str(folder),
            "filenames": [names[i] for i in keep],
            "light_intensities": ints[keep],
            "intensity_normalized": normalize_intensity,
            "gamma": gamma,
            "response": None if response is None else "table",
            "frame": "OpenCV (converted from DiLiGenT's x right, y up, z towards the camera)",
        },
    )
    return scene.validate()
