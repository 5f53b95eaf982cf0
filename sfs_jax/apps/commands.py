"""The bodies of the ``sfs-jax`` commands (:mod:`sfs_jax.apps.cli` parses the command line,
reads and checks the config and the output folder, then calls one of these).

Each takes the parsed arguments and the checked input (a :class:`~sfs_jax.config.Config`, a
:class:`~sfs_jax.apps.rig.RigConfig`) and the output folder, prints what it did and returns the
exit status.  Input problems found here (data files, shapes) raise
:class:`~sfs_jax.scene.DataError`, a fit without a finite energy :class:`FitError`; the command
line turns both into one line and exit status 2.
"""

from __future__ import annotations

import csv
import logging
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ..calibration import response_exponent_from_reference
from ..errors import InputError
from ..fitting import fit_scene
from ..fitting.batch import batch_summary, fit_batch
from ..fitting.light_model import model_lights
from ..fitting.problem import material_from_config
from ..fitting.selection import ladder_table
from ..fitting.stages import FitError, termination
from ..integration import (
    bilateral_integrate_normals,
    depth_error_after_scale,
    depth_error_after_shift,
    integrate_normals,
)
from ..integration_bilateral import discontinuity_strength
from ..io._common import read_mask, read_npy
from ..io.formats import decode
from ..io.images import to_unit_float
from ..io.intrinsics import check_image_size, read_intrinsics
from ..io.load import load_scene
from ..model.camera import OrthographicCamera, PinholeCamera
from ..model.lights import DirectionalLight
from ..model.render import SceneParams, render
from ..outputs import atomic_output_dir, write_depth_outputs, write_images_npy, write_json, write_outputs
from ..scene import DataError
from .rig.experiment import analyse_rig
from .rig.report import format_table, write_rig_outputs

log = logging.getLogger("sfs_jax")

__all__ = [
    "FitError",
    "setup_jax_cache",
    "fit",
    "fit_batch_configs",
    "render_images",
    "read_normals",
    "integrate",
    "rig",
    "calibrate_response",
]


def setup_jax_cache():
    """JAX's persistent compilation cache (fits compile for tens of seconds; reruns reuse it):
    ``$SFS_JAX_CACHE``, default ``~/.cache/sfs_jax/jax``; a cache the process configured itself
    (``JAX_COMPILATION_CACHE_DIR``, a test run, a notebook) is left as it is."""
    if jax.config.jax_compilation_cache_dir:
        return
    cache = os.environ.get("SFS_JAX_CACHE", str(Path.home() / ".cache" / "sfs_jax" / "jax"))
    try:
        jax.config.update("jax_compilation_cache_dir", cache)
        # every program, however quick to compile: a fit also runs ~100 small op-by-op programs
        # (the start, the scoring), 45 ms each to compile and 4.6 s together at 48² (of 12.5 s)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    except Exception:  # pragma: no cover - older jax
        pass


def fit(args, cfg, out: Path) -> int:
    """``sfs-jax fit``: load, fit, write the output folder, print the result."""
    t0 = time.perf_counter()
    scene = load_scene(cfg)
    load_s = time.perf_counter() - t0
    h, w = scene.shape
    log.info(
        f"sfs-jax fit: {scene.name}: {scene.num_images} images {h}x{w}, {int(np.sum(scene.mask))} mask pixels, "
        f"model light={cfg.model.light} reflectance={cfg.model.reflectance}, refine={cfg.fit.refine} "
        f"solver={cfg.fit.solver} (loaded in {load_s:.2f} s)"
    )
    result = fit_scene(scene, cfg, log=log.info, verbose=args.verbose)
    path = write_outputs(result, scene, cfg, out, overwrite=cfg.output.overwrite, extra_report={"load_s": load_s})
    m = result.metrics
    line = f"done in {result.timing['total_s']:.2f} s (compile {result.timing['compile_s']:.2f} s, fit {result.timing['fit_s']:.2f} s)"
    if "mean_angular_error_deg" in m:
        line += (
            f"; mean angular error {m['mean_angular_error_deg']:.3f} deg (median {m['median_angular_error_deg']:.3f})"
        )
    log.info(line)
    if result.model.get("ladder"):
        log.info("model ladder (held-out error: mean data cost per residual on the held-out images):")
        log.info(ladder_table(result.model["ladder"]))
    amb = result.model.get("ambient")
    log.info(
        f"model fitted: light={result.model['light']} reflectance={result.model['reflectance']}"
        f" albedo={result.model.get('albedo')}"
        + (f" ambient={amb:.4g}" if amb else "")
        + (" (chosen by model: auto)" if result.model.get("selected") else "")
    )
    term = termination(result.stages)
    state = (
        "converged: every stage met its tolerance"
        if term["converged"]
        else f"not converged: stage(s) {', '.join(term['stages'])} ended with {term['result']}"
    )
    log.info(f"{state}; outputs in {path}")
    return 0


def summary_markdown(rows: list[dict]) -> str:
    """A Markdown table of ``rows`` (one dict per member, the first's keys as columns)."""
    cols = list(rows[0])
    cell = lambda v: f"{v:.4g}" if isinstance(v, float) else str(v)  # noqa: E731
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(cell(r.get(c, "")) for c in cols) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def write_summary(rows: list[dict], d: Path) -> None:
    """``summary.csv`` and ``summary.md`` of a batch's members in folder ``d``."""
    cols = list(dict.fromkeys(k for r in rows for k in r))
    with open(d / "summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        w.writerows(rows)
    (d / "summary.md").write_text(summary_markdown([{c: r.get(c, "") for c in cols} for r in rows]))


def fit_batch_configs(args, cfgs: list, out: Path) -> int:
    """``sfs-jax fit-batch``: load every config's scene, fit them as a batch
    (:func:`sfs_jax.fitting.batch.fit_batch`), write one sub-folder per config (named after its
    file's stem, as ``sfs-jax fit`` writes it) and ``summary.csv`` / ``summary.md``."""
    t0 = time.perf_counter()
    scenes = [load_scene(c) for c in cfgs]
    load_s = (time.perf_counter() - t0) / len(cfgs)
    names = [Path(c).stem for c in args.configs]
    log.info(
        f"sfs-jax fit-batch: {len(scenes)} captures ({', '.join(names)}), loaded in {time.perf_counter() - t0:.2f} s"
    )
    results = fit_batch(scenes, cfgs, log=log.info)
    rows = batch_summary(names, results)
    with atomic_output_dir(out, overwrite=cfgs[0].output.overwrite) as d:
        for name, res, scene, c in zip(names, results, scenes, cfgs):
            write_outputs(res, scene, c, d / name, extra_report={"load_s": load_s})
        write_summary(rows, d)
    log.info(summary_markdown(rows))
    log.info(
        f"done in {time.perf_counter() - t0:.2f} s; outputs in {out} (one folder per config, summary.csv, summary.md)"
    )
    return 0


def render_images(args, cfg, out: Path) -> int:
    """``sfs-jax render``: the config's scene rendered to ``out/images.npy``."""
    scene = load_scene(cfg)
    if cfg.render.geometry == "synthetic":
        if cfg.data.format != "synthetic":
            raise InputError(
                "render.geometry: synthetic needs data.format: synthetic; "
                "use render.geometry: ground_truth to render loaded data"
            )
        images = scene.images
    else:
        truth = scene.truth
        if truth is None or truth.depth is None or truth.albedo is None:
            raise InputError(f"render.geometry: ground_truth needs true depth and albedo, which {scene.name} lacks")
        lights = model_lights(scene.lights, cfg.model.light, cfg.model.light_radius_init)
        mat = material_from_config(scene, cfg, jnp.asarray(truth.albedo))
        if truth.material is not None and cfg.model.reflectance == "lambert":
            mat = truth.material if truth.material.lobe == "none" else mat
        params = SceneParams(jnp.asarray(truth.depth), mat, lights, jnp.ones(scene.num_images))
        vis = None if truth.visibility is None else jnp.asarray(truth.visibility)
        images = np.asarray(render(params, scene.camera, jnp.asarray(scene.mask), vis))
    path = write_images_npy(np.asarray(images, np.float32), out, overwrite=cfg.output.overwrite)
    log.info(f"rendered {images.shape} ({cfg.render.geometry}, light model {cfg.model.light}) to {path}/images.npy")
    return 0


def read_normals(path: Path, frame: str) -> tuple[np.ndarray, np.ndarray | None]:
    """A normal map (image or .npy, (H, W, 3)) as unit normals in the OpenCV frame, and the mask
    it carries: an image's alpha channel (≥ half opaque = inside; ``normals.png`` of a fit), the
    finite pixels of a .npy with NaNs (``normals.npy``), else None.  ``frame`` opengl (x right,
    y up, z towards the camera: the usual PNG) or opencv.  Outside the mask the normals are 0."""
    if not path.is_file():
        raise DataError(f"normal map {path} not found")
    mask = None
    if path.suffix == ".npy":
        n = np.asarray(read_npy(path, "normal map"), np.float64)
        if n.ndim == 3 and not np.isfinite(n).all():
            mask = np.isfinite(n).all(-1)
    else:
        px = to_unit_float(decode(path), path).astype(np.float64)  # alpha kept
        if px.ndim == 3 and px.shape[-1] in (2, 4):
            px, mask = px[..., :-1], px[..., -1] >= 0.5
        n = px * 2.0 - 1.0
    if n.ndim != 3 or n.shape[-1] != 3:
        raise DataError(f"{path}: a normal map must be (H, W, 3), got shape {n.shape}")
    if mask is not None:
        n = np.where(mask[..., None], n, 0.0)
    if frame == "opengl":  # x right, y up, z towards the camera → OpenCV
        n = n * np.array([1.0, -1.0, -1.0])
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    return n / np.where(norm > 0, norm, 1.0), mask


def integrate(args, out: Path) -> int:
    """``sfs-jax integrate``: a normal map integrated to depth (orthographic, or perspective with --K)."""
    normals, carried = read_normals(Path(args.normals), args.frame)
    h, w = normals.shape[:2]
    if args.mask:
        mask = read_mask(Path(args.mask), (h, w))
    else:  # the normal map's alpha or NaNs, else the pixels with a normal
        mask = carried if carried is not None else np.linalg.norm(normals, axis=-1) > 0.5
    if not mask.any():
        raise DataError(f"the mask of {args.mask or args.normals} has no pixels: check the file")
    if args.K:
        intrinsics = read_intrinsics(args.K)  # 3x3 text, OpenCV YAML/XML or COLMAP cameras.txt
        check_image_size(intrinsics, h, w)
        # the normals are of the (undistorted) image: the pinhole without its distortion
        camera = PinholeCamera(intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy)
        scale = args.depth if args.depth else 1.0
    else:
        camera = OrthographicCamera(1.0, (w - 1) / 2, (h - 1) / 2)
        scale = args.depth if args.depth else 0.0
    t0 = time.perf_counter()
    cuts = None
    if args.method == "bilateral":  # the weights too: the detected discontinuities
        depth, weights = bilateral_integrate_normals(
            jnp.asarray(normals), jnp.asarray(mask), camera, median_depth=scale
        )
        depth, cuts = np.asarray(depth), discontinuity_strength(weights, mask)
    else:
        depth = np.asarray(
            integrate_normals(jnp.asarray(normals), jnp.asarray(mask), camera, method=args.method, median_depth=scale)
        )
    dt = time.perf_counter() - t0
    report = {
        "normals": str(args.normals),
        "method": args.method,
        "seconds": dt,
        "camera": "pinhole" if args.K else "orthographic",
        "median_depth": scale,
    }
    if args.depth_gt:
        gt = np.asarray(read_npy(args.depth_gt, "--depth-gt"), np.float64)
        if gt.shape != (h, w):
            raise DataError(f"--depth-gt {args.depth_gt}: shape {gt.shape}, expected the normal map's ({h}, {w})")
        fn = depth_error_after_scale if args.K else depth_error_after_shift
        report["mean_abs_depth_error"] = float(fn(jnp.asarray(depth), jnp.asarray(gt), jnp.asarray(mask & (gt > 0))))
    if cuts is not None:
        report["discontinuous_fraction"] = float(np.mean(cuts[mask] > 0.5))
        report["bilateral_iterations"] = weights.iterations
    path = write_depth_outputs(depth, mask, camera, out, overwrite=args.overwrite, report=report, discontinuities=cuts)
    line = f"integrated {h}x{w} normals ({args.method}, {report['camera']}) in {dt:.2f} s"
    if "mean_abs_depth_error" in report:
        line += f"; mean absolute depth error {report['mean_abs_depth_error']:.4g}"
    log.info(line + f"; outputs in {path}")
    return 0


def rig(args, rig_cfg, out: Path) -> int:
    """``sfs-jax rig``: the rig analysis (:mod:`sfs_jax.apps.rig`) and its output folder."""
    report = analyse_rig(rig_cfg, log=log.info)
    path = write_rig_outputs(report, out, overwrite=args.overwrite)
    log.info(format_table(report))
    log.info(report["verdict"])
    log.info(
        f"outputs in {path} (rig_report.json, deviation.png, effective_lights.json; {report['timing']['total_s']:.1f} s)"
    )
    return 0


def calibrate_response(args, cfg, out: Path) -> int:
    """``sfs-jax calibrate response``: the response exponent g (``data.gamma``) from the config's
    images of a matte sphere."""
    if cfg.data.format == "synthetic":
        raise DataError(
            "calibrate response needs loaded images of a matte sphere (data.format diligent, uw_psm, folder, mitsuba)"
        )
    given = cfg.data.gamma if cfg.data.gamma is not None else cfg.data.response
    cfg.data.gamma, cfg.data.response = None, None  # calibrate on the values as stored
    # at the files' resolution: a downsampled mask (blocks wholly inside) is a smaller circle, and
    # block means of unlinearised values are not values of the response (both bias the exponent)
    downsample, cfg.data.downsample = cfg.data.downsample, 1
    if cfg.data.saturation is None:
        cfg.data.saturation = args.saturation
    scene = load_scene(cfg)
    if not isinstance(scene.lights, DirectionalLight):
        raise DataError(f"calibrate response needs directional lights; {scene.name} has {type(scene.lights).__name__}")
    cal = response_exponent_from_reference(
        scene.images,
        scene.mask,
        np.asarray(scene.lights.direction),
        valid=scene.valid,
        saturation=None,
        min_cos=args.min_cos,
        erode=args.erode,
    )
    report = {
        "config": str(args.config),
        "overrides": args.set,
        "object": scene.name,
        "gamma": cal.gamma,
        "per_channel": cal.per_channel,
        "rms": cal.rms,
        "rms_without_response": cal.rms_linear,
        "pixels_used": cal.n_pixels,
        "circle_cx_cy_radius": cal.circle,
        "min_cos": args.min_cos,
        "gamma_check": cal.gamma_check,
        "check_cos": cal.check_cos,
        "stable": cal.stable(),
        "erode": args.erode,
        "saturation": cfg.data.saturation,
        "ignored_config_response": given,
        "ignored_downsample": downsample,
        "intensities": np.asarray(cal.intensities).tolist(),
        "normals": "sphere fitted to the mask's outline (orthographic), not any ground truth",
    }
    with atomic_output_dir(out, overwrite=args.overwrite) as d:  # complete or not there
        write_json(d / "response.json", report)
    chans = "" if cal.per_channel is None else " (per channel " + ", ".join(f"{g:.4f}" for g in cal.per_channel) + ")"
    log.info(
        f"response exponent of {scene.name}: gamma = {cal.gamma:.4f}{chans}; raw rms {cal.rms:.5f} "
        f"(exponent 1: {cal.rms_linear:.5f}) over {cal.n_pixels} values"
    )
    if cal.gamma_check is not None:
        log.info(f"check: the pixels with n.l > {cal.check_cos} alone give gamma = {cal.gamma_check:.4f}")
    if not cal.stable():
        log.warning(
            f"the exponent is not stable ({cal.gamma:.4f} vs {cal.gamma_check:.4f}): this shading is not "
            "a power of n.l (light model or response not a power law); it is no camera property, do not use it"
        )
    else:
        log.info(f"use it with: data: {{gamma: {cal.gamma:.4f}}}   (or --set data.gamma={cal.gamma:.4f})")
    log.info(f"outputs in {out}/response.json")
    return 0
