"""The depth map as a triangle mesh (PLY), in the frame a viewer expects.

Frames (``output.mesh_frame``):

    opengl   x right, y up, z towards the viewer (the default: MeshLab, Blender, three.js)
    opencv   the camera frame of the fit: x right, y down, z forward

OpenGL coordinates are the OpenCV ones with y and z negated, a rotation by 180° about x
(determinant +1): it keeps every triangle's winding, so faces that face the camera in one frame
face the viewer in the other, and the vertex normals turn with the vertices.
"""

from __future__ import annotations

from pathlib import Path

import jax.numpy as jnp
import numpy as np

from ..errors import InputError
from ..model.camera import backproject

__all__ = ["MESH_FRAMES", "mesh_from_depth", "to_mesh_frame", "write_ply"]

#: the PLY header comment of each frame
MESH_FRAMES = {
    "opengl": "frame opengl: x right, y up, z towards the viewer (the OpenCV camera frame with y and z negated)",
    "opencv": "frame opencv (camera frame): x right, y down, z forward",
}
_FLIP = {"opengl": np.array([1.0, -1.0, -1.0], np.float32), "opencv": np.ones(3, np.float32)}


def mesh_from_depth(camera, depth, mask, cuts=None):
    """Triangulate a depth map: the back-projected points X = z·d(u, v) of the in-mask pixels
    (:func:`sfs_jax.model.camera.backproject`), and two triangles for every 2×2 block of in-mask
    pixels, wound so the right-hand face normal points towards the camera (−z); no triangle for
    a block with a pair of ``cuts`` (cut_u, cut_v) on its edges (no wall across a depth step).

    Returns ``vertices`` (N, 3) float32 in row-major pixel order (OpenCV camera frame),
    ``faces`` (F, 3) int32 and ``index`` (H, W) int, the vertex of each pixel (−1 outside the mask)."""
    m = np.asarray(mask, bool)
    z = np.where(m, np.asarray(depth, np.float64), 1.0)
    points = np.asarray(backproject(camera, jnp.asarray(z, jnp.float32)), np.float32)
    index = np.full(m.shape, -1, np.int64)
    index[m] = np.arange(int(m.sum()))
    a, b = index[:-1, :-1], index[:-1, 1:]  # (v, u), (v, u+1)
    c, d = index[1:, :-1], index[1:, 1:]  # (v+1, u), (v+1, u+1)
    full = (a >= 0) & (b >= 0) & (c >= 0) & (d >= 0)
    if cuts is not None:
        cu, cv = (np.asarray(x, bool) for x in cuts)
        full &= ~(cu[:-1, :-1] | cu[1:, :-1] | cv[:-1, :-1] | cv[:-1, 1:])
    a, b, c, d = a[full], b[full], c[full], d[full]
    # (u,v) → (u,v+1) → (u+1,v): cross((0,1,0), (1,0,0)) = (0,0,-1), towards the camera
    faces = np.concatenate([np.stack([a, c, b], -1), np.stack([b, c, d], -1)]).astype(np.int32)
    return points[m], faces, index


def to_mesh_frame(vectors, frame: str) -> np.ndarray:
    """Points or normals (N, 3) of the OpenCV camera frame in ``frame`` (see the module docstring)."""
    if frame not in _FLIP:
        raise InputError(f"mesh frame {frame!r}: choose one of {sorted(_FLIP)}")
    return np.asarray(vectors, np.float32) * _FLIP[frame]


def write_ply(path: Path, vertices, faces, colors=None, normals=None, comments=()):
    """Binary little-endian PLY: float x, y, z [nx, ny, nz] [uchar red, green, blue] per vertex,
    ``uchar int vertex_indices`` per face."""
    v = np.asarray(vertices, np.float32)
    f = np.asarray(faces, np.int32)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    props = ["property float x", "property float y", "property float z"]
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
        props += ["property float nx", "property float ny", "property float nz"]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        props += ["property uchar red", "property uchar green", "property uchar blue"]
    vert = np.empty(len(v), dtype=fields)
    vert["x"], vert["y"], vert["z"] = v[:, 0], v[:, 1], v[:, 2]
    if normals is not None:
        n = np.asarray(normals, np.float32)
        vert["nx"], vert["ny"], vert["nz"] = n[:, 0], n[:, 1], n[:, 2]
    if colors is not None:
        col = np.asarray(colors, np.uint8)
        vert["red"], vert["green"], vert["blue"] = col[:, 0], col[:, 1], col[:, 2]
    face = np.empty(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"], face["i"] = 3, f
    header = ["ply", "format binary_little_endian 1.0"]
    header += [f"comment {c}" for c in comments]
    header += [
        f"element vertex {len(v)}",
        *props,
        f"element face {len(f)}",
        "property list uchar int vertex_indices",
        "end_header",
    ]
    with open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(vert.tobytes())
        fh.write(face.tobytes())
