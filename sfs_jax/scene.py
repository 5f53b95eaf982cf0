"""Scene data: what a loader or the synthetic generator hands to the renderer and the fitter."""

from __future__ import annotations

import dataclasses
import logging
from typing import Any

import numpy as np

from .errors import InputError
from .model.lights import DirectionalLight, Light, num_lights

log = logging.getLogger("sfs_jax")

__all__ = ["check_shading", "check_light_sides", "TRUTH_FIELDS", "DataError", "Scene", "Truth"]

#: what a renderer or generator knows about a scene and a capture does not
TRUTH_FIELDS = ("depth", "normals", "albedo", "specular", "visibility", "coverage", "material")


class DataError(InputError):
    """Bad input data: the message names the file or array and says how to fix it."""


def check_shading(values, valid=None) -> None:
    """Refuse a stack that carries no shading: all zero, or one value everywhere (all saturated,
    or blank), or every pixel marked saturated.  ``values`` are the (K, P[, C]) pixels inside
    the mask, ``valid`` their (K, P) residual flags."""
    if valid is not None and not np.asarray(valid).any():
        raise DataError(
            "every pixel inside the mask is saturated (at or above data.saturation) in every image: "
            "take the images with a shorter exposure, or raise data.saturation"
        )
    lo, hi = float(np.min(values)), float(np.max(values))
    if hi <= 0.0:
        raise DataError("the images are all zero inside the mask: check the exposure, the files and the mask")
    if hi - lo <= 1e-6 * max(abs(hi), 1.0):
        raise DataError(
            f"the images have one value ({hi:.4g}) everywhere inside the mask, so they carry no shading "
            "(all saturated, or blank): take them with a shorter exposure, or check the files"
        )


def check_light_sides(lights) -> None:
    """Directional lights must light the side the camera sees (direction towards the light with
    z < 0 in the camera frame, z forward).  All of them on the far side is a frame or sign error:
    refused; some of them: a warning naming them."""
    if not isinstance(lights, DirectionalLight):
        return
    z = np.asarray(lights.direction, np.float64).reshape(-1, 3)[:, 2]
    behind = np.flatnonzero(z > 0.0)
    if behind.size == z.size:
        raise DataError(
            f"every light points at the object's far side (direction towards the light with z > 0 in the "
            f"camera frame: x right, y down, z forward; first {z[0]:+.3f}): check the light file's frame "
            "(opengl: y up, z towards the camera) or the sign of the directions"
        )
    if behind.size:
        log.warning(
            f"light(s) {', '.join(map(str, behind[:8]))}{' ...' if behind.size > 8 else ''} are behind the "
            "object (direction z > 0): they light only what the camera cannot see"
        )


@dataclasses.dataclass
class Truth:
    """Ground truth of a scene: for metrics, outputs and forward-model checks only.

    Nothing the fit, its start, model selection or preprocessing reads comes from here;
    :func:`sfs_jax.fitting.fit_scene` fits :meth:`Scene.inputs`, the scene without it.

    depth:      (H, W) camera-frame z
    normals:    (H, W, 3) unit normals in the camera frame (x right, y down, z forward), facing
                the camera
    albedo:     (H, W) or (H, W, C); specular: (H, W) specular strength
    visibility: (K, H, W) cast-shadow factor (1 lit, 0 in shadow) the images were rendered with
    coverage:   (H, W) fraction of each pixel's footprint the object covers (silhouette pixels < 1)
    material:   the :class:`~sfs_jax.model.reflectance.Material` the images were rendered with
    """

    depth: np.ndarray | None = None
    normals: np.ndarray | None = None
    albedo: np.ndarray | None = None
    specular: np.ndarray | None = None
    visibility: np.ndarray | None = None
    coverage: np.ndarray | None = None
    material: Any = None

    def map(self, pixel_fn, stack_fn=None, normals_fn=None) -> Truth:
        """Each map transformed: ``pixel_fn`` on (H, W[, C]) maps, ``stack_fn`` on the (K, H, W)
        visibility, ``normals_fn`` (default ``pixel_fn``) on the normals; the material is
        dropped (its per-pixel maps would need the same transform)."""
        stack_fn = stack_fn or (lambda a: np.stack([pixel_fn(x) for x in a]))
        normals_fn = normals_fn or pixel_fn
        opt = lambda a, fn: None if a is None else fn(a)
        return Truth(
            depth=opt(self.depth, pixel_fn),
            normals=opt(self.normals, normals_fn),
            albedo=opt(self.albedo, pixel_fn),
            specular=opt(self.specular, pixel_fn),
            visibility=opt(self.visibility, stack_fn),
            coverage=opt(self.coverage, pixel_fn),
        )


@dataclasses.dataclass
class Scene:
    """A stack of K images with everything known about how they were taken.

    images:   (K, H, W) or (K, H, W, C) float32, linear radiance
    mask:     (H, W) bool, pixels of the object
    camera:   a :class:`~sfs_jax.model.camera.PinholeCamera` or :class:`~sfs_jax.model.camera.OrthographicCamera`
    lights:   one stacked light module with leading axis K (see :func:`sfs_jax.model.lights.stack`)
    valid:    optional (K, H, W) bool, pixels that carry a residual (unsaturated, not known-bad)
    known_depth: optional (H, W) float, sparse known depths for the partial-depth prior (e.g.
              from a depth sensor; camera-frame z in the fit's units), NaN where unknown
    known_weight: optional (H, W) float >= 0, the per-pixel confidence of ``known_depth``
              (None: 1 at every known pixel)
    cuts:     optional (2, H, W) bool, depth discontinuities: cuts[0][v, u] marks the pair of
              pixels (u, v), (u + 1, v) and cuts[1][v, u] the pair (u, v), (u, v + 1) as lying on
              different surfaces, which no finite difference spans (the fit's start detects
              them from the images, ``model.discontinuities: detect``)
    truth:    optional :class:`Truth` (ground truth: metrics and checks only, never a fit input)
    meta:     free-form facts (source, units, light model the data were made with, ...)

    Everything but ``truth`` is an input: what a capture has, or what the user gives.
    """

    images: np.ndarray
    mask: np.ndarray
    camera: Any
    lights: Any
    valid: np.ndarray | None = None
    known_depth: np.ndarray | None = None
    known_weight: np.ndarray | None = None
    cuts: np.ndarray | None = None
    name: str = "scene"
    truth: Truth | None = None
    meta: dict = dataclasses.field(default_factory=dict)

    def inputs(self) -> Scene:
        """The scene as a capture has it: everything but the ground truth."""
        return dataclasses.replace(self, truth=None)

    @property
    def num_images(self) -> int:
        return int(self.images.shape[0])

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.mask.shape)

    def validate(self) -> Scene:
        """Check shapes and values; raise :class:`DataError` naming the problem and the fix."""
        im = self.images
        if im.ndim not in (3, 4):
            raise DataError(f"images must be (K, H, W) or (K, H, W, C), got shape {im.shape}")
        if self.mask.shape != im.shape[1:3]:
            raise DataError(
                f"mask shape {self.mask.shape} differs from the image size {im.shape[1:3]}; "
                "give a mask of the same height and width as the images"
            )
        if not self.mask.any():
            raise DataError("the mask has no pixels: check the mask file or the threshold that made it")
        if not np.isfinite(im[:, self.mask]).all():
            bad = int((~np.isfinite(im[:, self.mask])).sum())
            raise DataError(
                f"images contain {bad} non-finite values (NaN/Inf) inside the mask; "
                "fix the files or mark those pixels invalid"
            )
        check_shading(im[:, self.mask], None if self.valid is None else self.valid[:, self.mask])
        if not isinstance(self.lights, Light):
            raise DataError(
                f"Scene.lights must be one light object with a light per image (e.g. "
                f"sfs_jax.DirectionalLight(directions, intensities)), got {type(self.lights).__name__}; "
                "arrays of directions or positions go to sfs_jax.fit(images, mask, lights=...)"
            )
        k = num_lights(self.lights)
        if k != im.shape[0]:
            raise DataError(f"{im.shape[0]} images but {k} lights: give one light per image")
        check_light_sides(self.lights)
        for name in ("depth", "normals", "albedo", "coverage"):
            a = None if self.truth is None else getattr(self.truth, name)
            if a is not None and a.shape[:2] != self.mask.shape:
                raise DataError(f"ground-truth {name} has shape {a.shape}, expected {self.mask.shape}")
        for name in ("known_depth", "known_weight"):
            a = getattr(self, name)
            if a is not None and np.shape(a) != self.mask.shape:
                raise DataError(f"{name} has shape {np.shape(a)}, expected the image size {self.mask.shape}")
        if self.cuts is not None and np.shape(self.cuts) != (2, *self.mask.shape):
            raise DataError(
                f"cuts has shape {np.shape(self.cuts)}, expected (2, H, W) = {(2, *self.mask.shape)}: "
                "the pairs cut along u, then along v"
            )
        return self

    def cut_pairs(self) -> tuple | None:
        """(cut_u, cut_v), bool (H, W) each (:mod:`sfs_jax.model.geometry`), or None."""
        return None if self.cuts is None else tuple(np.asarray(self.cuts, bool))

    def known_depth_weights(self) -> np.ndarray | None:
        """(H, W) float64 weight of each known depth (0 where unknown or outside the mask), or
        None without a partial-depth prior."""
        if self.known_depth is None:
            return None
        known = np.isfinite(np.asarray(self.known_depth)) & np.asarray(self.mask, bool)
        w = np.ones(self.mask.shape) if self.known_weight is None else np.asarray(self.known_weight, np.float64)
        return np.where(known, w, 0.0)
