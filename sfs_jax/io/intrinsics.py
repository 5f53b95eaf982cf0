"""Camera intrinsics files: a 3×3 text matrix, OpenCV FileStorage (YAML or XML), COLMAP ``cameras.txt``.

The format is told by the content first, then the extension: a ``%YAML`` header or a ``.yaml`` /
``.yml`` name is OpenCV YAML, ``<opencv_storage>`` or ``.xml`` is OpenCV XML, a text file whose
lines read ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...`` is COLMAP, any other text file is K as
three rows of three numbers (examples of each: docs/inputs_and_truth.md)::

    # K.txt
    800.0   0.0 319.5
      0.0 800.0 239.5
      0.0   0.0   1.0

    # calib.yaml (cv::FileStorage; XML: the same nodes under <opencv_storage>, each matrix
    # <camera_matrix type_id="opencv-matrix"><rows>3</rows><cols>3</cols><dt>d</dt><data>...)
    %YAML:1.0
    ---
    image_width: 640
    image_height: 480
    camera_matrix: !!opencv-matrix
       rows: 3
       cols: 3
       dt: d
       data: [800., 0., 319.5, 0., 800., 239.5, 0., 0., 1.]
    distortion_coefficients: !!opencv-matrix
       rows: 1
       cols: 5
       dt: d
       data: [-0.1, 0.01, 0., 0., 0.]

    # cameras.txt (COLMAP)
    # CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]
    1 OPENCV 640 480 800 800 320 240 -0.1 0.01 0 0

OpenCV's names ``camera_matrix`` / ``cameraMatrix`` / ``K`` and ``distortion_coefficients`` /
``dist_coeffs`` / ``distCoeffs`` / ``D`` are read, and the size from ``image_width`` and
``image_height`` (or ``width``/``height``, ``image_size``/``imageSize`` = [w, h]).

Distortion: OpenCV's k1 k2 p1 p2 [k3 [k4 k5 k6]] (the rational model); the thin-prism and
tilted-sensor terms of the 12/14-coefficient models must be zero.  COLMAP models: SIMPLE_PINHOLE
(f cx cy), PINHOLE (fx fy cx cy), SIMPLE_RADIAL (f cx cy k), RADIAL (f cx cy k1 k2), OPENCV
(fx fy cx cy k1 k2 p1 p2), FULL_OPENCV (fx fy cx cy k1 k2 p1 p2 k3 k4 k5 k6).

Pixel convention: OpenCV's and this package's pixel centres lie at integers (the first pixel's
centre is (0, 0)); COLMAP's first pixel centre is (0.5, 0.5), so its principal point is moved by
−½ pixel here: c = c_COLMAP − ½.
"""

from __future__ import annotations

import dataclasses
import re
import xml.etree.ElementTree as ET

import numpy as np
import yaml

from ..model.camera import Distortion, PinholeCamera
from ..scene import DataError
from ._common import require_file

__all__ = [
    "Intrinsics",
    "read_intrinsics",
    "check_image_size",
    "distortion_from_list",
    "distortion_from_mapping",
    "OPENCV_COEFFICIENTS",
    "COLMAP_MODELS",
]

#: OpenCV's distortion coefficients, in its order (4, 5, 8, 12 or 14 of them)
OPENCV_COEFFICIENTS = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4", "tau_x", "tau_y")
#: the coefficients :class:`~sfs_jax.model.camera.Distortion` models (the rest must be zero)
SUPPORTED_COEFFICIENTS = OPENCV_COEFFICIENTS[:8]
#: COLMAP camera model → its parameter names, in cameras.txt's order
COLMAP_MODELS = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k1"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
    "FULL_OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
}
K_NAMES = ("camera_matrix", "cameraMatrix", "K")
D_NAMES = ("distortion_coefficients", "dist_coeffs", "distCoeffs", "D")


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in this package's pixel convention, OpenCV-ordered distortion
    coefficients, and the (width, height) they were calibrated at (None where the file has none)."""

    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple = ()
    size: tuple | None = None
    source: str = ""

    def camera(self) -> PinholeCamera:
        return PinholeCamera(self.fx, self.fy, self.cx, self.cy, distortion_from_list(self.distortion, self.source))


# --------------------------------------------------------------------------- distortion


def _unsupported(names, source):
    return DataError(
        f"{source}: distortion coefficients {', '.join(names)} (OpenCV's thin-prism / tilted-sensor "
        f"terms) are not supported; recalibrate without CALIB_THIN_PRISM_MODEL / CALIB_TILTED_MODEL "
        f"(supported: {' '.join(SUPPORTED_COEFFICIENTS)})"
    )


def distortion_from_list(coeffs, source) -> Distortion:
    """OpenCV's coefficient list (k1, k2, p1, p2, k3, k4, k5, k6, s1..s4, τx, τy; missing ones 0) as a
    :class:`Distortion`; non-zero thin-prism or tilt terms are refused by name."""
    try:
        c = [float(v) for v in np.asarray(coeffs, np.float64).reshape(-1)]
    except (TypeError, ValueError) as e:
        raise DataError(f"{source}: distortion must be a list of numbers (OpenCV's k1 k2 p1 p2 k3 ...): {e}") from e
    if len(c) > len(OPENCV_COEFFICIENTS):
        raise DataError(
            f"{source}: {len(c)} distortion coefficients, OpenCV has at most 14 ({' '.join(OPENCV_COEFFICIENTS)})"
        )
    if not np.isfinite(c).all():
        raise DataError(f"{source}: distortion coefficients contain NaN or Inf: fix the values")
    extra = [n for n, v in zip(OPENCV_COEFFICIENTS[8:], c[8:]) if v != 0.0]
    if extra:
        raise _unsupported(extra, source)
    return Distortion(**dict(zip(SUPPORTED_COEFFICIENTS, c)))


def distortion_from_mapping(coeffs: dict, source) -> Distortion:
    """A mapping {k1: .., p1: .., k4: ..} (missing ones 0) as a :class:`Distortion`."""
    unknown = sorted(set(coeffs) - set(OPENCV_COEFFICIENTS))
    if unknown:
        raise DataError(
            f"{source}: unknown distortion coefficients {unknown}; allowed: {' '.join(SUPPORTED_COEFFICIENTS)}"
        )
    return distortion_from_list([coeffs.get(n, 0.0) for n in OPENCV_COEFFICIENTS], source)


# --------------------------------------------------------------------------- K and size


def _check_K(K, source) -> tuple:
    """(fx, fy, cx, cy) of K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (a positive multiple of it)."""
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3):
        raise DataError(
            f"{source}: the camera matrix must be 3×3, got shape {K.shape}; give [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]"
        )
    if not np.isfinite(K).all():
        raise DataError(f"{source}: the camera matrix contains NaN or Inf: fix the values")
    if K[2, 2] <= 0 or np.any(K[[1, 2, 2], [0, 0, 1]] != 0):
        raise DataError(
            f"{source}: {K.tolist()} is not an intrinsics matrix; expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]"
        )
    K = K / K[2, 2]
    if abs(K[0, 1]) > 1e-9 * abs(K[0, 0]):
        raise DataError(
            f"{source}: the camera matrix has skew K[0,1] = {K[0, 1]:.6g}, not supported; give K with K[0,1] = 0"
        )
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DataError(f"{source}: focal lengths fx = {K[0, 0]:.6g}, fy = {K[1, 1]:.6g} must be > 0 (pixels)")
    return float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])


def check_image_size(intrinsics: Intrinsics, height: int, width: int) -> None:
    """A DataError when the file's calibration size is not the images' (width × height)."""
    if intrinsics.size is None or tuple(intrinsics.size) == (width, height):
        return
    w0, h0 = intrinsics.size
    raise DataError(
        f"{intrinsics.source}: the intrinsics are for {w0}×{h0} images but the images are {width}×{height}; "
        f"use the calibration of {width}×{height} images (or rescale fx, cx by {width / w0:.4g} and fy, cy by "
        f"{height / h0:.4g} and remove the size from the file)"
    )


# --------------------------------------------------------------------------- OpenCV FileStorage


def _numbers(value, what, source) -> np.ndarray:
    if isinstance(value, str):
        value = value.split()
    try:
        a = np.asarray(value, np.float64)
    except (TypeError, ValueError) as e:
        raise DataError(f"{source}: {what} is not numeric ({e}); fix the values") from e
    return a


def _integer(value, what, source) -> int:
    a = _numbers(value, what, source).reshape(-1)
    if a.size != 1 or a[0] != int(a[0]):
        raise DataError(f"{source}: {what} must be one integer, got {value!r}")
    return int(a[0])


def _matrix(node, name, source) -> np.ndarray:
    """An ``opencv-matrix`` node {rows, cols, dt, data} (or a plain list of numbers) as an array."""
    where = f"{name!r}"
    if isinstance(node, dict):
        if "data" not in node:
            raise DataError(f"{source}: {where} has no 'data'; an opencv-matrix needs rows, cols, dt and data")
        data = _numbers(node["data"], where, source).reshape(-1)
        if "rows" in node and "cols" in node:
            rows, cols = _integer(node["rows"], "rows", source), _integer(node["cols"], "cols", source)
            if rows * cols != data.size:
                raise DataError(
                    f"{source}: {where} says {rows}×{cols} but has {data.size} values; fix rows, cols or data"
                )
            return data.reshape(rows, cols)
        return data
    return _numbers(node, where, source)


def _opencv_yaml(text, source) -> dict:
    """cv::FileStorage YAML, whose ``%YAML:1.0`` directive and ``!!opencv-matrix`` tags PyYAML rejects."""
    body = re.sub(r"^%YAML.*$", "", text, flags=re.M)
    body = re.sub(r"!!opencv-(nd-)?matrix", "", body)
    try:
        nodes = yaml.safe_load(body)
    except yaml.YAMLError as e:
        raise DataError(
            f"cannot parse the OpenCV YAML file {source}: {' '.join(str(e).split())}; fix its syntax"
        ) from e
    if not isinstance(nodes, dict):
        raise DataError(f"OpenCV YAML file {source} must be a mapping with camera_matrix (cv::FileStorage)")
    return nodes


def _opencv_xml(text, source) -> dict:
    """cv::FileStorage XML: ``<opencv_storage>`` of ``<name type_id="opencv-matrix">`` and scalars."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        raise DataError(f"cannot parse the OpenCV XML file {source}: {e}; fix its syntax") from e
    if root.tag != "opencv_storage":
        raise DataError(f"{source}: the root element is <{root.tag}>, expected <opencv_storage> (cv::FileStorage XML)")
    nodes = {}
    for child in root:
        if len(child):
            nodes[child.tag] = {sub.tag: (sub.text or "").strip() for sub in child}
        else:
            nodes[child.tag] = (child.text or "").strip()
    return nodes


def _first(nodes, names):
    return next((nodes[n] for n in names if n in nodes), None)


def _storage_size(nodes, source):
    """(width, height) from image_width/image_height, width/height or image_size = [w, h]."""
    for wk, hk in (("image_width", "image_height"), ("width", "height")):
        if wk in nodes and hk in nodes:
            return _integer(nodes[wk], wk, source), _integer(nodes[hk], hk, source)
    size = _first(nodes, ("image_size", "imageSize"))
    if size is None:
        return None
    s = _matrix(size, "image_size", source).reshape(-1)
    if s.size != 2:
        raise DataError(f"{source}: image_size must be [width, height], got {s.tolist()}")
    return int(s[0]), int(s[1])


def _from_storage(nodes, source) -> Intrinsics:
    K = _first(nodes, K_NAMES)
    if K is None:
        raise DataError(f"{source} has no camera matrix (keys {sorted(nodes)}); name it one of {', '.join(K_NAMES)}")
    fx, fy, cx, cy = _check_K(_matrix(K, "camera_matrix", source), source)
    D = _first(nodes, D_NAMES)
    dist = () if D is None else tuple(_matrix(D, "distortion_coefficients", source).reshape(-1).tolist())
    distortion_from_list(dist, source)  # refuse unsupported terms now, with the file's name
    return Intrinsics(fx, fy, cx, cy, dist, _storage_size(nodes, source), str(source))


# --------------------------------------------------------------------------- COLMAP


def _colmap_lines(text):
    return [ln.split() for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]


def _looks_colmap(text) -> bool:
    lines = _colmap_lines(text)
    return bool(lines) and len(lines[0]) >= 4 and re.fullmatch(r"[A-Za-z_]\w*", lines[0][1]) is not None


def _colmap(text, source, camera_id=None) -> Intrinsics:
    """One camera of COLMAP's cameras.txt (CAMERA_ID MODEL WIDTH HEIGHT PARAMS...)."""
    cameras = {}
    for toks in _colmap_lines(text):
        if len(toks) < 4:
            raise DataError(f"{source}: line {' '.join(toks)!r} is not CAMERA_ID MODEL WIDTH HEIGHT PARAMS...")
        cameras[toks[0]] = toks
    if camera_id is None:
        if len(cameras) != 1:
            raise DataError(f"{source} holds {len(cameras)} cameras (ids {sorted(cameras)}); choose one with camera_id")
        toks = next(iter(cameras.values()))
    elif str(camera_id) in cameras:
        toks = cameras[str(camera_id)]
    else:
        raise DataError(f"{source} has no camera {camera_id} (ids {sorted(cameras)}); give one of these as camera_id")
    cam_id, model, width, height, *params = toks
    if model not in COLMAP_MODELS:
        raise DataError(
            f"{source}: camera {cam_id} has COLMAP model {model}, which is not supported; use one of "
            f"{', '.join(COLMAP_MODELS)} (or undistort the images with COLMAP's image_undistorter to PINHOLE)"
        )
    names = COLMAP_MODELS[model]
    if len(params) != len(names):
        raise DataError(
            f"{source}: camera {cam_id} ({model}) has {len(params)} parameters, the model takes "
            f"{len(names)} ({' '.join(names)}); fix the line"
        )
    try:
        p = dict(zip(names, map(float, params)))
        size = int(width), int(height)
    except ValueError as e:
        raise DataError(f"{source}: camera {cam_id} has a non-numeric size or parameter ({e}); fix the line") from e
    if not np.isfinite(list(p.values())).all():
        raise DataError(f"{source}: camera {cam_id} has NaN or Inf parameters: fix the values")
    fx, fy = p.get("fx", p.get("f")), p.get("fy", p.get("f"))
    if fx <= 0 or fy <= 0:
        raise DataError(f"{source}: camera {cam_id} has focal length {fx:.6g}, {fy:.6g}; it must be > 0 (pixels)")
    dist = tuple(p.get(n, 0.0) for n in SUPPORTED_COEFFICIENTS)
    return Intrinsics(fx, fy, p["cx"] - 0.5, p["cy"] - 0.5, dist, size, str(source))


# --------------------------------------------------------------------------- entry point


def _text_matrix(path) -> Intrinsics:
    try:
        K = np.loadtxt(path, ndmin=2, dtype=np.float64)
    except ValueError as e:
        raise DataError(
            f"intrinsics file {path} is not a 3×3 matrix of numbers ({e}); give three rows of three numbers"
        ) from e
    return Intrinsics(*_check_K(K, path), source=str(path))


def read_intrinsics(path, camera_id=None) -> Intrinsics:
    """Intrinsics from a 3×3 text file, an OpenCV YAML/XML file or COLMAP's cameras.txt (the
    format told by content, then extension; see the module docstring).  ``camera_id`` picks one
    camera of a COLMAP file holding several."""
    path = require_file(path, "intrinsics file")
    try:
        text = path.read_text()
    except UnicodeDecodeError as e:
        raise DataError(f"intrinsics file {path} is not text: give a .txt, .yaml, .yml or .xml file") from e
    head, ext = text.lstrip()[:64], path.suffix.lower()
    if head.startswith("%YAML") or (ext in (".yaml", ".yml") and not head.startswith("<")):
        return _from_storage(_opencv_yaml(text, path), path)
    if head.startswith("<") or ext == ".xml":
        return _from_storage(_opencv_xml(text, path), path)
    if _looks_colmap(text):
        return _colmap(text, path, camera_id)
    return _text_matrix(path)
