"""Writing a fit to disk: arrays, lights, viewable images, a mesh, the config and a report.

:func:`write_outputs` fills one output folder::

    depth.npy     (H, W)       float32, depth z along the optical axis, NaN outside the mask
    normals.npy   (H, W, 3)    float32 unit normals, camera frame (x right, y down, z forward),
                               facing the camera (n·X < 0), NaN outside the mask
    albedo.npy    (H, W[, C])  float32, NaN outside the mask
    specular.npy  (H, W)       float32 specular strength (zeros for Lambert), NaN outside the mask
    lights.json   the fitted lights, one entry per image, every parameter of the light module
    normals.png, albedo.png, depth.png, residuals.png[, angular_error.png]   (``output.png``)
    mesh.ply      the depth map as a triangle mesh with albedo vertex colours   (``output.ply``)
    config.yaml   the resolved configuration
    report.json   metrics, timing, solver steps per stage, model, start, machine; with a
                  partial-depth prior, ``depth_prior`` (known depths used, the fit's RMSE against them)

The folder appears complete or not at all: everything is written into a hidden sibling
``.<name>.tmp-XXXX`` that is renamed into place at the end (and removed if anything fails).
:func:`write_images_npy` does the same for ``sfs-jax render``'s image stack.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import platform
import shutil
import tempfile
from pathlib import Path

import equinox as eqx
import imageio.v3 as iio
import jax
import jax.numpy as jnp
import numpy as np
import yaml

from .fitting.metrics import angular_error_deg
from .fitting.stages import termination
from .model.camera import backproject
from .model.geometry import normals_from_depth
from .model.lights import num_lights

try:
    import resource  # peak memory in the report; Unix only
except ImportError:  # pragma: no cover - Windows
    resource = None

__all__ = [
    "write_outputs",
    "write_images_npy",
    "atomic_output_dir",
    "module_to_json",
    "lights_to_json",
    "mesh_from_depth",
    "write_ply",
    "normals_to_rgb",
    "tone_map",
    "residual_rms",
    "contact_sheet",
    "to_jsonable",
    "write_json",
    "write_depth_outputs",
    "build_report",
    "machine",
]


# --------------------------------------------------------------------------- the folder


def _exists_message(out_dir: Path) -> str:
    return f"output folder {out_dir} exists: pass --overwrite or choose another --out"


@contextlib.contextmanager
def atomic_output_dir(out_dir, overwrite: bool = False):
    """Yield a temporary sibling folder ``.<name>.tmp-XXXX``; on success it becomes ``out_dir``.

    Without ``overwrite`` an existing ``out_dir`` raises :class:`FileExistsError` (before
    anything is written, and again at the end should one have appeared meanwhile).  With it,
    the old folder is moved aside only once the new one is complete, then deleted.  If the body
    raises, the temporary folder is removed and ``out_dir`` is left as it was."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise FileExistsError(_exists_message(out_dir))
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=out_dir.parent))
    try:
        yield tmp
        _move_into_place(tmp, out_dir, overwrite)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _move_into_place(tmp: Path, out_dir: Path, overwrite: bool):
    """Rename ``tmp`` to ``out_dir``; an existing ``out_dir`` is moved aside first (overwrite)
    and put back if the rename fails."""
    if not (out_dir.exists() or out_dir.is_symlink()):
        os.rename(tmp, out_dir)
        return
    if not overwrite:
        raise FileExistsError(_exists_message(out_dir))
    old = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.old-", dir=out_dir.parent)) / out_dir.name
    os.rename(out_dir, old)
    try:
        os.rename(tmp, out_dir)
    except BaseException:
        os.rename(old, out_dir)
        shutil.rmtree(old.parent, ignore_errors=True)
        raise
    shutil.rmtree(old.parent, ignore_errors=True)


# --------------------------------------------------------------------------- JSON


def to_jsonable(x):
    """Plain Python for :func:`json.dump`: numpy / JAX scalars → float / int / bool, arrays →
    nested lists, dataclasses and mappings → dicts, tuples → lists, paths → strings, and
    non-finite floats → None (strict JSON has no NaN)."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type) and not isinstance(x, eqx.Module):
        return to_jsonable(dataclasses.asdict(x))
    if isinstance(x, eqx.Module):
        return module_to_json(x)
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, set)):
        return [to_jsonable(v) for v in x]
    if isinstance(x, (str, bool)) or x is None:
        return x
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        x = float(x)
        return x if math.isfinite(x) else None
    if isinstance(x, np.bool_):
        return bool(x)
    if hasattr(x, "shape") and hasattr(x, "dtype"):  # numpy or JAX array
        a = np.asarray(x)
        return to_jsonable(a.item()) if a.ndim == 0 else [to_jsonable(v) for v in a]
    return str(x)


def write_json(path: Path, obj):
    """``obj`` as strict JSON (:func:`to_jsonable`, indented) in ``path``."""
    path.write_text(json.dumps(to_jsonable(obj), indent=2, allow_nan=False) + "\n")


def module_to_json(module) -> dict:
    """An equinox module as ``{"type": class name, field: value, ...}``, walking every field
    (static ones included) and nested modules such as a light's falloff; arrays become lists."""
    out = {"type": type(module).__name__}
    for f in dataclasses.fields(module):
        v = getattr(module, f.name)
        out[f.name] = module_to_json(v) if isinstance(v, eqx.Module) else to_jsonable(v)
    return out


def _unstack(lights, k: int, i: int):
    """Light ``i`` of a rig stacked along a leading axis of length ``k`` (unstacked leaves are
    shared by every light and kept whole)."""

    def pick(x):
        if eqx.is_array(x) and x.ndim >= 1 and x.shape[0] == k:
            return x[i]
        return x

    return jax.tree.map(pick, lights)


def lights_to_json(lights) -> dict:
    """``{"frame": ..., "lights": [one entry per light]}`` for a stacked light module (see
    :func:`sfs_jax.model.lights.stack`); each entry is :func:`module_to_json` of that light."""
    k = num_lights(lights)
    return {
        "frame": "opencv camera frame: x right, y down, z forward; lengths in scene units",
        "lights": [module_to_json(_unstack(lights, k, i)) for i in range(k)],
    }


# --------------------------------------------------------------------------- arrays and images


def _masked(a, mask) -> np.ndarray:
    """float32 copy of ``a`` (H, W, ...) with NaN outside ``mask`` (H, W)."""
    a = np.array(a, np.float32)
    a[~np.asarray(mask, bool)] = np.nan
    return a


def _save_npy(path: Path, a):
    np.save(path, np.ascontiguousarray(a))


def tone_map(values, reference=None, percentile: float = 99.0) -> np.ndarray:
    """Linear values scaled so the ``percentile`` of the finite ``reference`` (default: the
    values) maps to 1, clipped to [0, 1]; non-finite values become 0."""
    v = np.asarray(values, np.float64)
    ref = v if reference is None else np.asarray(reference, np.float64)
    ref = ref[np.isfinite(ref)]
    top = float(np.percentile(ref, percentile)) if ref.size else 1.0
    top = top if top > 0 else (float(ref.max()) if ref.size and ref.max() > 0 else 1.0)
    out = np.clip(v / top, 0.0, 1.0)
    return np.where(np.isfinite(out), out, 0.0)


def _to_uint8(x) -> np.ndarray:
    return np.round(np.clip(x, 0.0, 1.0) * 255.0).astype(np.uint8)


def _to_rgb(a) -> np.ndarray:
    """(H, W) or (H, W, C) → (H, W, 3): grey is repeated, other channel counts than 3 averaged."""
    a = np.asarray(a)
    if a.ndim == 2:
        return np.repeat(a[..., None], 3, -1)
    if a.shape[-1] == 3:
        return a
    return np.repeat(np.nanmean(a, -1, keepdims=True), 3, -1)


def normals_to_rgb(normals, mask, background: float = 0.0) -> np.ndarray:
    """The usual normal-map colouring, RGB = (n' + 1)/2 with n' = (n_x, -n_y, -n_z) the normal
    in the viewer's frame (x right, y up, z towards the viewer): a sphere is bluish in the
    middle, red to the right, green at the top.  ``background`` (0 black, 1 white) outside
    ``mask``.  Returns float (H, W, 3) in [0, 1]."""
    n = np.asarray(normals, np.float64) * np.array([1.0, -1.0, -1.0])
    rgb = np.clip((n + 1.0) / 2.0, 0.0, 1.0)
    m = np.asarray(mask, bool)
    rgb[~m] = background
    return np.where(np.isfinite(rgb), rgb, background)


def residual_rms(predicted, observed, mask) -> np.ndarray:
    """Per-pixel RMS of predicted − observed over the image stack (and channels), sqrt(mean_k
    (Î_k - I_k)²): (K, H, W[, C]) → (H, W), NaN outside ``mask``."""
    r = np.asarray(predicted, np.float64) - np.asarray(observed, np.float64)
    axes = (0,) if r.ndim == 3 else (0, 3)
    rms = np.sqrt(np.mean(r * r, axis=axes))
    rms[~np.asarray(mask, bool)] = np.nan
    return rms


def _colormap_rgba(values, cmap: str = "viridis") -> np.ndarray:
    """A scalar map (H, W) through a matplotlib colormap over its finite range (the minimum,
    e.g. the nearest depth, darkest), uint8 RGBA with alpha 0 (and black) where it is NaN."""
    # lazy: matplotlib adds 0.65-0.85 s to this module's 3-4 s import; only the PNG writers need it
    import matplotlib

    v = np.asarray(values, np.float64)
    ok = np.isfinite(v)
    lo, hi = (float(v[ok].min()), float(v[ok].max())) if ok.any() else (0.0, 1.0)
    t = (v - lo) / (hi - lo) if hi > lo else np.zeros_like(v)
    rgba = matplotlib.colormaps[cmap](np.where(ok, t, 0.0))
    rgba[~ok] = 0.0
    return _to_uint8(rgba)


def _save_png(path: Path, image_uint8):
    iio.imwrite(path, image_uint8, extension=".png")


def _save_figure_map(path: Path, values, title: str, colorbar_label: str, cmap: str = "magma"):
    """A scalar map with a colorbar and a title, rendered off-screen (matplotlib's Agg canvas
    via the object API: no pyplot, so the caller's backend and figures are untouched)."""
    # lazy: matplotlib adds 0.65-0.85 s to this module's 3-4 s import; only the PNG writers need it
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    v = np.ma.masked_invalid(np.asarray(values, np.float64))
    h, w = v.shape
    fig = Figure(figsize=(5.0, 5.0 * h / w + 0.6), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    im = ax.imshow(v, cmap=cmap, interpolation="nearest")
    ax.set_title(title, fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])
    fig.colorbar(im, ax=ax, label=colorbar_label)
    fig.savefig(path, format="png", bbox_inches="tight")


def contact_sheet(images, max_images: int = 16, gap: int = 2) -> np.ndarray:
    """Up to ``max_images`` images (K, H, W[, C]) tiled on a near-square grid with ``gap``
    black pixels between tiles, tone-mapped together by their 99th percentile (so relative
    brightness is kept); uint8 (rows, cols[, 3])."""
    im = np.asarray(images, np.float64)[:max_images]
    if im.ndim == 4 and im.shape[-1] != 3:
        im = im.mean(-1)
    k, h, w = im.shape[:3]
    cols = int(math.ceil(math.sqrt(k)))
    rows = int(math.ceil(k / cols))
    sheet = np.zeros((rows * h + (rows - 1) * gap, cols * w + (cols - 1) * gap) + im.shape[3:])
    scaled = tone_map(im)
    for i in range(k):
        r, c = divmod(i, cols)
        sheet[r * (h + gap) : r * (h + gap) + h, c * (w + gap) : c * (w + gap) + w] = scaled[i]
    return _to_uint8(sheet)


# --------------------------------------------------------------------------- mesh


def mesh_from_depth(camera, depth, mask):
    """Triangulate a depth map: the back-projected points X = z·d(u, v) of the in-mask pixels
    (:func:`sfs_jax.model.camera.backproject`), and two triangles for every 2×2 block of in-mask
    pixels, wound so the right-hand face normal points towards the camera (−z).

    Returns ``vertices`` (N, 3) float32 in row-major pixel order, ``faces`` (F, 3) int32 and
    ``index`` (H, W) int, the vertex of each pixel (−1 outside the mask)."""
    m = np.asarray(mask, bool)
    z = np.where(m, np.asarray(depth, np.float64), 1.0)
    points = np.asarray(backproject(camera, jnp.asarray(z, jnp.float32)), np.float32)
    index = np.full(m.shape, -1, np.int64)
    index[m] = np.arange(int(m.sum()))
    a, b = index[:-1, :-1], index[:-1, 1:]  # (v, u), (v, u+1)
    c, d = index[1:, :-1], index[1:, 1:]  # (v+1, u), (v+1, u+1)
    full = (a >= 0) & (b >= 0) & (c >= 0) & (d >= 0)
    a, b, c, d = a[full], b[full], c[full], d[full]
    # (u,v) → (u,v+1) → (u+1,v): cross((0,1,0), (1,0,0)) = (0,0,-1), towards the camera
    faces = np.concatenate([np.stack([a, c, b], -1), np.stack([b, c, d], -1)]).astype(np.int32)
    return points[m], faces, index


def write_ply(path, vertices, faces, colors=None, normals=None, comments=()):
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


# --------------------------------------------------------------------------- report


def machine() -> dict:
    """Where the outputs were computed: platform, Python, CPUs, JAX backend and devices, package
    versions and the peak resident memory so far (MiB, Unix)."""
    versions = {}
    for name in ("jax", "jaxlib", "optimistix", "equinox", "lineax", "numpy"):
        try:
            versions[name] = __import__(name).__version__
        except (ImportError, AttributeError):
            versions[name] = None
    out = {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "jax_backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "versions": versions,
    }
    if resource is not None:
        kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
        out["peak_rss_mib"] = kib / 1024.0
    return out


def build_report(result, scene, extra_report: dict | None = None) -> dict:
    """The content of ``report.json`` (see :func:`write_outputs`); JSON-ready."""
    extra = dict(extra_report or {})
    timing = dict(result.timing)
    extra_timing = extra.pop("timing", {}) or {}
    load_s = extra.pop("load_s", extra_timing.pop("load_s", None))
    timing.update(extra_timing)
    if load_s is not None:
        timing["load_s"] = float(load_s)
        timing["fit_total_s"] = timing.get("total_s")
        timing["total_s"] = float(load_s) + float(timing.get("total_s") or 0.0)
    steps = [dataclasses.asdict(s) for s in result.stages]
    report = {
        "scene": {
            "name": scene.name,
            "height": scene.shape[0],
            "width": scene.shape[1],
            "num_images": scene.num_images,
            "mask_pixels": int(np.sum(scene.mask)),
        },
        "metrics": dict(result.metrics),
        "timing": timing,
        "steps": steps,
        "total_steps": int(sum(s["steps"] for s in steps)),
        "final_cost": steps[-1]["cost"] if steps else None,
        "termination": termination(result.stages),
        "start": {
            "working_distance": result.init.get("working_distance"),
            "truth_inputs": list(result.init.get("truth_inputs", [])),
        },
        "model": {k: v for k, v in result.model.items() if k != "ladder"},
        "model_ladder": list(result.model.get("ladder", [])),
        "init": dict(result.init),
        "machine": machine(),
    }
    if getattr(result, "depth_prior", None) is not None:
        # the partial-depth prior: known depths used and the fit's RMSE against them
        report["depth_prior"] = dict(result.depth_prior)
    report.update(extra)
    return to_jsonable(report)


# --------------------------------------------------------------------------- the writers


def _write_arrays(d: Path, result, mask):
    _save_npy(d / "depth.npy", _masked(result.depth, mask))
    _save_npy(d / "normals.npy", _masked(result.normals, mask))
    _save_npy(d / "albedo.npy", _masked(result.albedo, mask))
    spec = np.zeros(mask.shape, np.float32) if result.specular is None else result.specular
    _save_npy(d / "specular.npy", _masked(np.broadcast_to(spec, mask.shape), mask))


def _write_pngs(d: Path, result, scene, mask):
    _save_png(d / "normals.png", _to_uint8(normals_to_rgb(result.normals, mask)))
    albedo = _masked(result.albedo, mask)
    _save_png(d / "albedo.png", _to_uint8(tone_map(albedo)))
    _save_png(d / "depth.png", _colormap_rgba(_masked(result.depth, mask)))
    k = result.images.shape[0]
    _save_figure_map(
        d / "residuals.png",
        residual_rms(result.images, scene.images, mask),
        f"per-pixel RMS of predicted − observed over {k} images\n"
        "(linear image intensity, the units of the input images)",
        "RMS residual (image intensity)",
    )
    if scene.truth is not None and scene.truth.normals is not None:
        err = np.full(mask.shape, np.nan)
        err[mask] = angular_error_deg(result.normals, scene.truth.normals, mask)
        _save_figure_map(
            d / "angular_error.png",
            err,
            f"normal angular error vs ground truth (degrees)\nmean {np.nanmean(err):.2f}°, median {np.nanmedian(err):.2f}°",
            "angular error (degrees)",
        )


def _write_mesh(d: Path, result, scene, mask):
    vertices, faces, _ = mesh_from_depth(scene.camera, result.depth, mask)
    colors = _to_uint8(_to_rgb(tone_map(_masked(result.albedo, mask)))[mask])
    write_ply(
        d / "mesh.ply",
        vertices,
        faces,
        colors=colors,
        normals=np.asarray(result.normals)[mask],
        comments=(
            "sfs_jax depth map mesh: one vertex per in-mask pixel (row-major), two triangles per 2x2 block",
            "camera frame (OpenCV): x right, y down, z forward; scene units; faces wound towards the camera",
            "colour: albedo scaled to its 99th percentile",
        ),
    )


def _write_config(d: Path, cfg):
    (d / "config.yaml").write_text(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False))


def write_outputs(result, scene, cfg, out_dir, overwrite: bool = False, extra_report: dict | None = None) -> Path:
    """Write a :class:`~sfs_jax.fitting.driver.FitResult` of ``scene`` to ``out_dir`` (files listed in the
    module docstring), atomically: the folder appears complete or not at all.

    ``cfg.output.png`` / ``cfg.output.ply`` switch the PNGs and the mesh off.  ``extra_report``
    is merged into ``report.json`` (its ``load_s``, or ``timing.load_s``, joins the timing and
    is added to ``total_s``).  An existing ``out_dir`` raises :class:`FileExistsError` unless
    ``overwrite``; then it is replaced once the new folder is complete.  Returns ``out_dir``."""
    out_dir = Path(out_dir)
    mask = np.asarray(scene.mask, bool)
    report = build_report(result, scene, extra_report)
    with atomic_output_dir(out_dir, overwrite) as d:
        _write_arrays(d, result, mask)
        write_json(d / "lights.json", lights_to_json(result.params.lights))
        if cfg.output.png:
            _write_pngs(d, result, scene, mask)
        if cfg.output.ply:
            _write_mesh(d, result, scene, mask)
        _write_config(d, cfg)
        report["files"] = sorted(p.name for p in d.iterdir()) + ["report.json"]
        write_json(d / "report.json", report)
    return out_dir


def write_images_npy(images, out_dir, overwrite: bool = False) -> Path:
    """Write a rendered stack (K, H, W[, C]) to ``out_dir`` atomically: ``images.npy`` (float32)
    and ``images.png``, a :func:`contact_sheet` of up to 16 of them.  Returns ``out_dir``."""
    out_dir = Path(out_dir)
    images = np.asarray(images, np.float32)
    if images.ndim not in (3, 4):
        raise ValueError(f"images must be (K, H, W) or (K, H, W, C), got shape {images.shape}")
    with atomic_output_dir(out_dir, overwrite) as d:
        _save_npy(d / "images.npy", images)
        _save_png(d / "images.png", contact_sheet(images))
    return out_dir


def write_depth_outputs(depth, mask, camera, out_dir, overwrite: bool = False, report: dict | None = None) -> Path:
    """Outputs of ``sfs-jax integrate``, atomically: ``depth.npy`` (NaN outside the mask),
    ``depth.png``, ``mesh.ply`` and ``report.json``.  Returns ``out_dir``."""
    out_dir = Path(out_dir)
    mask = np.asarray(mask, bool)
    depth = np.asarray(depth, np.float32)
    with atomic_output_dir(out_dir, overwrite) as d:
        _save_npy(d / "depth.npy", _masked(depth, mask))
        _save_png(d / "depth.png", _colormap_rgba(_masked(depth, mask)))
        z = np.where(mask, depth, np.nanmedian(depth[mask]))
        normals = np.asarray(normals_from_depth(camera, jnp.asarray(z), jnp.asarray(mask)))
        vertices, faces, _ = mesh_from_depth(camera, z, mask)
        write_ply(
            d / "mesh.ply",
            vertices,
            faces,
            normals=normals[mask],
            comments=(
                "sfs_jax integrated depth map: one vertex per in-mask pixel",
                "camera frame (OpenCV): x right, y down, z forward",
            ),
        )
        write_json(d / "report.json", {**(report or {}), "machine": machine()})
    return out_dir
