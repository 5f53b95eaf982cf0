"""Writing a fit to disk: arrays, lights, images other tools open, a mesh, the config, a report.

:func:`write_outputs` fills one output folder::

    depth.npy     (H, W)       float32, depth z along the optical axis, NaN outside the mask
    depth.tiff    (H, W)       the same, a float32 TIFF (depth.exr too with the [exr] extra)
    normals.npy   (H, W, 3)    float32 unit normals, camera frame (x right, y down, z forward),
                               facing the camera (n·X < 0), NaN outside the mask
    albedo.npy    (H, W[, C])  float32, NaN outside the mask
    specular.npy  (H, W)       float32 specular strength (zeros for Lambert), NaN outside the mask
    mask.png      (H, W)       8 bit, 255 inside the mask
    lights.json   the fitted lights, one entry per image, every parameter of the light module
    normals.png (RGBA, alpha = mask), albedo.png (sRGB), depth.png, residuals.png[,
                  angular_error.png]   (``output.png``; encodings: :mod:`.images`)
    mesh.ply      the depth map as a triangle mesh with albedo vertex colours, in
                  ``output.mesh_frame`` (:mod:`.mesh`)   (``output.ply``)
    config.yaml   the resolved configuration
    report.json   metrics, timing, solver steps and termination per stage, model, start,
                  machine; with a partial-depth prior, ``depth_prior`` (:mod:`.report`)

The folder appears complete or not at all (:mod:`.folder`).  :func:`write_images_npy` does the
same for ``sfs-jax render``'s image stack, :func:`write_depth_outputs` for ``sfs-jax integrate``.

The names below resolve on first use (PEP 562): the command line checks ``--out`` with
:func:`check_output_dir` (standard library only) before JAX, which the writers import, is loaded.
"""

import importlib as _importlib

#: the public names and the module each lives in
_EXPORTS = {
    "check_output_dir": "folder",
    "atomic_output_dir": "folder",
    "remove_partial_outputs": "folder",
    "to_jsonable": "serialize",
    "write_json": "serialize",
    "module_to_json": "serialize",
    "lights_to_json": "serialize",
    "tone_map": "images",
    "srgb_encode": "images",
    "normals_to_rgb": "images",
    "normals_rgba": "images",
    "mask_image": "images",
    "residual_rms": "images",
    "contact_sheet": "images",
    "save_depth_float": "images",
    "MESH_FRAMES": "mesh",
    "mesh_from_depth": "mesh",
    "to_mesh_frame": "mesh",
    "write_ply": "mesh",
    "machine": "report",
    "fit_termination": "report",
    "build_report": "report",
    "write_outputs": "writers",
    "write_images_npy": "writers",
    "write_depth_outputs": "writers",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(_importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
