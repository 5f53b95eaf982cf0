"""The writers of the commands' output folders (each atomic: :func:`atomic_output_dir`)."""

from __future__ import annotations

from pathlib import Path

import jax.numpy as jnp
import numpy as np
import yaml

from ..errors import InputError
from ..fitting.metrics import angular_error_deg
from ..model.geometry import normals_from_depth_jit
from .folder import atomic_output_dir
from .images import (
    colormap_rgba,
    contact_sheet,
    mask_image,
    masked,
    normals_rgba,
    residual_rms,
    save_depth_float,
    save_figure_map,
    save_png,
    srgb_encode,
    to_rgb,
    to_uint8,
    tone_map,
)
from .mesh import MESH_FRAMES, mesh_from_depth, to_mesh_frame, write_ply
from .report import build_report, machine
from .serialize import lights_to_json, write_json

__all__ = ["write_outputs", "write_images_npy", "write_depth_outputs"]


def _save_npy(path: Path, a):
    np.save(path, np.ascontiguousarray(a))


def _albedo_srgb(albedo, mask) -> np.ndarray:
    """The albedo as displayed: tone-mapped (99th percentile → 1), then sRGB-encoded; uint8."""
    return to_uint8(srgb_encode(tone_map(masked(albedo, mask))))


def _write_arrays(d: Path, result, mask):
    _save_npy(d / "depth.npy", masked(result.depth, mask))
    _save_npy(d / "normals.npy", masked(result.normals, mask))
    _save_npy(d / "albedo.npy", masked(result.albedo, mask))
    spec = np.zeros(mask.shape, np.float32) if result.specular is None else result.specular
    _save_npy(d / "specular.npy", masked(np.broadcast_to(spec, mask.shape), mask))
    save_depth_float(d, result.depth, mask)
    save_png(d / "mask.png", mask_image(mask))


def _write_pngs(d: Path, result, scene, mask, normals_bits: int):
    save_png(d / "normals.png", normals_rgba(result.normals, mask, normals_bits))
    save_png(d / "albedo.png", _albedo_srgb(result.albedo, mask))
    save_png(d / "depth.png", colormap_rgba(masked(result.depth, mask)))
    k = result.images.shape[0]
    save_figure_map(
        d / "residuals.png",
        residual_rms(result.images, scene.images, mask),
        f"per-pixel RMS of predicted − observed over {k} images\n"
        "(linear image intensity, the units of the input images)",
        "RMS residual (image intensity)",
    )
    if result.discontinuities is not None:
        # grey: the mask; white: the pixels at a detected depth discontinuity
        save_png(d / "discontinuities.png", to_uint8(np.where(result.discontinuities, 1.0, 0.3 * mask)))
    if scene.truth is not None and scene.truth.normals is not None:
        err = np.full(mask.shape, np.nan)
        err[mask] = angular_error_deg(result.normals, scene.truth.normals, mask)
        save_figure_map(
            d / "angular_error.png",
            err,
            f"normal angular error vs ground truth (degrees)\nmean {np.nanmean(err):.2f}°, median {np.nanmedian(err):.2f}°",
            "angular error (degrees)",
        )


def _write_mesh(path: Path, camera, depth, normals, mask, frame: str, colors=None, what: str = "fitted", cuts=None):
    """``mesh.ply`` of ``depth`` in ``frame`` (:mod:`sfs_jax.outputs.mesh`), faces towards the viewer,
    none across the ``cuts`` of a depth discontinuity."""
    vertices, faces, _ = mesh_from_depth(camera, depth, mask, cuts)
    comments = [
        f"sfs_jax {what} depth map mesh: one vertex per in-mask pixel (row-major), two triangles per 2x2 block",
        MESH_FRAMES[frame] + "; scene units; faces wound towards the camera (counter-clockwise seen from it)",
    ]
    if colors is not None:
        comments.append("colour: albedo.png's, the tone-mapped albedo sRGB-encoded")
    write_ply(
        path,
        to_mesh_frame(vertices, frame),
        faces,
        colors=colors,
        normals=to_mesh_frame(np.asarray(normals)[mask], frame),
        comments=comments,
    )


def _write_config(d: Path, cfg):
    (d / "config.yaml").write_text(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False))


def write_outputs(result, scene, cfg, out_dir, overwrite: bool = False, extra_report: dict | None = None) -> Path:
    """Write a :class:`~sfs_jax.fitting.driver.FitResult` of ``scene`` to ``out_dir`` (files listed in
    :mod:`sfs_jax.outputs`), atomically: the folder appears complete or not at all.

    ``cfg.output.png`` / ``cfg.output.ply`` switch the PNGs and the mesh off,
    ``cfg.output.normals_16bit`` makes ``normals.png`` 16 bit, ``cfg.output.mesh_frame`` picks the
    mesh's axes.  ``extra_report`` is merged into ``report.json`` (its ``load_s``, or
    ``timing.load_s``, joins the timing and is added to ``total_s``).  An existing ``out_dir``
    raises :class:`FileExistsError` unless ``overwrite``; then it is replaced once the new folder
    is complete.  Returns ``out_dir``."""
    out_dir = Path(out_dir)
    mask = np.asarray(scene.mask, bool)
    report = build_report(result, scene, extra_report)
    out = cfg.output
    with atomic_output_dir(out_dir, overwrite) as d:
        _write_arrays(d, result, mask)
        write_json(d / "lights.json", lights_to_json(result.params.lights))
        if out.png:
            _write_pngs(d, result, scene, mask, 16 if out.normals_16bit else 8)
        if out.ply:
            colors = to_rgb(_albedo_srgb(result.albedo, mask))[mask]
            _write_mesh(
                d / "mesh.ply",
                scene.camera,
                result.depth,
                result.normals,
                mask,
                out.mesh_frame,
                colors,
                cuts=result.cuts,
            )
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
        raise InputError(f"images must be (K, H, W) or (K, H, W, C), got shape {images.shape}")
    with atomic_output_dir(out_dir, overwrite) as d:
        _save_npy(d / "images.npy", images)
        save_png(d / "images.png", contact_sheet(images))
    return out_dir


def write_depth_outputs(
    depth,
    mask,
    camera,
    out_dir,
    overwrite: bool = False,
    report: dict | None = None,
    mesh_frame: str = "opengl",
    discontinuities=None,
) -> Path:
    """Outputs of ``sfs-jax integrate``, atomically: ``depth.npy``, ``depth.tiff`` [``depth.exr``]
    (NaN outside the mask), ``mask.png``, ``depth.png``, ``mesh.ply`` (in ``mesh_frame``) and
    ``report.json``; with ``discontinuities`` (H, W in [0, 1], the bilateral method's cut
    strength) also ``discontinuities.png`` (8-bit grey, white where the stencil was cut).
    Returns ``out_dir``."""
    out_dir = Path(out_dir)
    mask = np.asarray(mask, bool)
    depth = np.asarray(depth, np.float32)
    with atomic_output_dir(out_dir, overwrite) as d:
        _save_npy(d / "depth.npy", masked(depth, mask))
        save_depth_float(d, depth, mask)
        save_png(d / "mask.png", mask_image(mask))
        save_png(d / "depth.png", colormap_rgba(masked(depth, mask)))
        if discontinuities is not None:
            save_png(d / "discontinuities.png", to_uint8(np.where(mask, discontinuities, 0.0)))
        z = np.where(mask, depth, np.nanmedian(depth[mask]))
        normals = np.asarray(normals_from_depth_jit(camera, jnp.asarray(z), jnp.asarray(mask)))
        _write_mesh(d / "mesh.ply", camera, z, normals, mask, mesh_frame, what="integrated")
        write_json(d / "report.json", {**(report or {}), "machine": machine()})
    return out_dir
