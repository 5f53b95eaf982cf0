"""Synthetic photometric-stereo scenes with exact ground truth, for tests, the demo and benchmarks.

:func:`make_scene` (:mod:`.generator`) composes small pieces, each usable on its own:

* geometry (:mod:`.surfaces`: :func:`sphere_depth`, :func:`plane_depth`, :func:`gaussian_heightfield`,
  :func:`vase_depth`, :func:`ramp_with_step`): every one intersects the camera's pixel-centre rays
  with the surface and returns a :class:`Surface` — depth z (H, W) (0 outside the mask), the mask
  and the true normals (H, W, 3), analytic (the gradient of the implicit surface at the hit),
  in the OpenCV camera frame and facing the camera;
* albedo maps (:mod:`.albedo`: :func:`uniform_albedo`, :func:`blob_albedo`, :func:`checker_albedo`);
* light rigs (:mod:`.rigs`: :func:`ring_rig`): K lights on a ring around the optical axis, aimed at the object;
* cast shadows (:mod:`.shadows`: :func:`cast_shadows`): screen-space marching of the depth map towards each light;
* sensor noise (:mod:`.noise`: :func:`add_noise`): Gaussian or signal-dependent ("shot").

The images are rendered by :func:`sfs_jax.model.render.render` **from the depth map** (finite-difference
normals; docs/model.md, Depth to normals), not from the analytic normals: a fit of the depth can then reproduce
the noise-free images exactly, and the only gap between the true surface and the best fit is the
finite-difference discretisation.  ``Scene.normals`` holds the analytic normals for the metrics.

Units: the default camera has fx = fy = 2·size (about 28° field of view), its principal point at
the image centre; every object sits around depth 5, lights are 5 units from the object's centre.
Everything is deterministic given ``seed``.
"""

from .albedo import ALBEDOS, blob_albedo, checker_albedo, uniform_albedo
from .generator import REFLECTANCES, make_scene
from .noise import NOISE_KINDS, add_noise
from .rigs import LIGHT_KINDS, ring_positions, ring_rig
from .shadows import cast_shadows
from .surfaces import (
    GEOMETRIES,
    OBJECT_DEPTH,
    Surface,
    camera_rays,
    default_camera,
    gaussian_heightfield,
    plane_depth,
    ramp_with_step,
    random_bumps,
    sphere_depth,
    vase_depth,
    vase_profile,
)

__all__ = [
    "Surface",
    "OBJECT_DEPTH",
    "default_camera",
    "camera_rays",
    "sphere_depth",
    "plane_depth",
    "random_bumps",
    "gaussian_heightfield",
    "vase_profile",
    "vase_depth",
    "ramp_with_step",
    "uniform_albedo",
    "blob_albedo",
    "checker_albedo",
    "ring_positions",
    "ring_rig",
    "cast_shadows",
    "add_noise",
    "make_scene",
    "GEOMETRIES",
    "ALBEDOS",
    "LIGHT_KINDS",
    "REFLECTANCES",
    "NOISE_KINDS",
]
