"""sfs_jax: differentiable shape from shading and photometric stereo in JAX."""

import os as _os

# jaxlib 0.10.2's XLA:CPU "YNN" fusion silently returns wrong values for some fused
# broadcast-multiply-reduce kernels above ~90x90 pixels (the renderer's vmap over lights hits it;
# jax-ml/jax#39103).  Disable that fusion unless the user chose a setting; XLA reads the flag when
# the first computation starts, so this works as long as sfs_jax is imported before one runs.
if "xla_cpu_experimental_ynn_fusion_type" not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "") + " --xla_cpu_experimental_ynn_fusion_type=").strip()

from . import camera, geometry, lights, reflectance, render
from .camera import Distortion, OrthographicCamera, PinholeCamera
from .lights import (
    BeamFalloff,
    DirectionalLight,
    DiscLight,
    HemisphereLight,
    PointLight,
    PolygonLight,
    PowerFalloff,
    SHLight,
    SphereLight,
)
from .reflectance import Material
from .render import SceneParams, checked_render
from .render import render as render_images
from .scene import DataError, Scene

__version__ = "0.1.0"

__all__ = [
    "BeamFalloff",
    "DataError",
    "DirectionalLight",
    "DiscLight",
    "Distortion",
    "HemisphereLight",
    "Material",
    "OrthographicCamera",
    "PinholeCamera",
    "PointLight",
    "PolygonLight",
    "PowerFalloff",
    "SHLight",
    "Scene",
    "SceneParams",
    "SphereLight",
    "camera",
    "checked_render",
    "geometry",
    "lights",
    "reflectance",
    "render",
    "render_images",
]
