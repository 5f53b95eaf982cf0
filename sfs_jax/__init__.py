"""sfs_jax: differentiable shape from shading and photometric stereo in JAX."""

import os as _os

# jaxlib 0.10.2's XLA:CPU "YNN" fusion silently returns wrong values for some fused
# broadcast-multiply-reduce kernels above ~90x90 pixels (the renderer's vmap over lights hits it;
# jax-ml/jax#39103).  Disable that fusion unless the user chose a setting; XLA reads the flag when
# the first computation starts, so this works as long as sfs_jax is imported before one runs.
# Older jaxlibs abort on a flag they do not know (0.4.30 did): pyproject.toml's floor is 0.10.2.
if "xla_cpu_experimental_ynn_fusion_type" not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "") + " --xla_cpu_experimental_ynn_fusion_type=").strip()

import importlib as _importlib

__version__ = "0.1.0"

#: the public names and the module each lives in; resolved on first use (PEP 562), so that
#: ``import sfs_jax`` (and ``sfs-jax --help``, a config error) answers before JAX is loaded
_EXPORTS = {
    "fit": "api",
    "as_lights": "api",
    "fit_scene": "fitting",
    "fit_batch": "fitting.batch",
    "FitResult": "fitting.driver",
    "load_scene": "io.load",
    "load_config": "config",
    "DEMO_CONFIG": "config",
    "config_from_dict": "config",
    "Config": "config",
    "ConfigError": "config",
    "DataError": "scene",
    "Scene": "scene",
    "Truth": "scene",
    "Distortion": "model.camera",
    "OrthographicCamera": "model.camera",
    "PinholeCamera": "model.camera",
    "BeamFalloff": "model.lights",
    "DirectionalLight": "model.lights",
    "DiscLight": "model.lights",
    "HemisphereLight": "model.lights",
    "PointLight": "model.lights",
    "PolygonLight": "model.lights",
    "PowerFalloff": "model.lights",
    "SHLight": "model.lights",
    "SphereLight": "model.lights",
    "Material": "model.reflectance",
    "SceneParams": "model.render",
    "checked_render": "model.render",
    "render": "model.render",
    "render_images": "model.render",
}
_RENAMED = {"render_images": "render"}  # public name: its name in its module, where they differ
_SUBMODULES = ("model", "fitting", "energy", "solvers", "io", "synthetic", "apps")
#: the model's modules, also reachable as sfs_jax.<name> (sfs_jax.lights, sfs_jax.camera, ...)
_MODEL = ("camera", "geometry", "lights", "reflectance")

__all__ = sorted(_EXPORTS) + list(_SUBMODULES) + list(_MODEL)


def __getattr__(name: str):
    if name in _EXPORTS:
        module = _importlib.import_module(f".{_EXPORTS[name]}", __name__)
        value = getattr(module, _RENAMED.get(name, name))
    elif name in _SUBMODULES:
        value = _importlib.import_module(f".{name}", __name__)
    elif name in _MODEL:
        value = _importlib.import_module(f".model.{name}", __name__)
    else:
        raise AttributeError(f"module 'sfs_jax' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
