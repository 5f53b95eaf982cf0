"""sfs_jax: differentiable shape from shading and photometric stereo in JAX."""

from . import camera, geometry, lights, reflectance, render
from .camera import OrthographicCamera, PinholeCamera, Distortion
from .lights import DirectionalLight, PointLight
from .reflectance import Material
from .render import SceneParams, render as render_images
from .scene import DataError, Scene

__version__ = "0.1.0"
