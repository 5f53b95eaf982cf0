"""The synthetic scene: geometry, albedo, a light rig, shadows and noise assembled and rendered."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..errors import InputError
from ..model.reflectance import Material
from ..model.render import SceneParams, render
from ..scene import Scene, Truth
from .albedo import ALBEDOS
from .noise import NOISE_KINDS, add_noise
from .rigs import ring_rig
from .shadows import cast_shadows
from .surfaces import GEOMETRIES, OBJECT_DEPTH, default_camera

__all__ = ["REFLECTANCES", "make_scene"]

REFLECTANCES = {"lambert": "none", "blinn_phong": "blinn_phong", "phong": "phong"}


def make_scene(
    scene: str = "sphere",
    *,
    size: int = 64,
    num_lights: int = 8,
    light_type: str = "point",
    light_radius: float = 0.0,
    light_distance: float = 5.0,
    light_polar_deg: float = 40.0,
    reflectance: str = "lambert",
    specular: float = 0.5,
    shininess: float = 30.0,
    ambient: float = 0.0,
    albedo: str = "uniform",
    noise: float = 0.0,
    noise_kind: str = "gaussian",
    shadows: bool = False,
    seed: int = 0,
    channels: int | None = None,
    camera=None,
    dtype=np.float32,
) -> Scene:
    """A synthetic scene: geometry ``scene`` (:data:`GEOMETRIES`) seen by ``camera`` (default
    :func:`default_camera`) at ``size`` × ``size``, lit by a :func:`ring_rig` of ``num_lights``
    lights of kind ``light_type`` aimed at the object centre, with ``reflectance`` ``'lambert'``,
    ``'blinn_phong'`` or ``'phong'`` (global ``specular`` strength and ``shininess``; an
    ``ambient`` offset b added to every pixel of the object, shadowed or not), an
    ``albedo`` map (:data:`ALBEDOS`; ``channels`` C gives colour), optional cast ``shadows``
    (:func:`cast_shadows`, stored in ``Scene.visibility``) and ``noise`` (:func:`add_noise`).

    Every parameter but ``camera`` and ``dtype`` is a key of the config's ``data`` section
    (:class:`sfs_jax.config.SyntheticData`, same name and default):
    ``make_scene(**cfg.data.scene_options(), camera=...)``.

    Images are rendered from the depth map (see :mod:`sfs_jax.synthetic`); ``Scene.normals`` are
    the analytic normals.  The rendering runs in JAX's default precision (enable x64 for float64);
    ``dtype`` is the dtype of the returned arrays.
    """
    if scene not in GEOMETRIES:
        raise InputError(f"scene must be one of {tuple(GEOMETRIES)}, got {scene!r}")
    if albedo not in ALBEDOS:
        raise InputError(f"albedo must be one of {tuple(ALBEDOS)}, got {albedo!r}")
    if reflectance not in REFLECTANCES:
        raise InputError(f"reflectance must be one of {tuple(REFLECTANCES)}, got {reflectance!r}")
    if noise_kind not in NOISE_KINDS:
        raise InputError(f"noise_kind must be one of {NOISE_KINDS}, got {noise_kind!r}")
    if size < 4:
        raise InputError(f"size must be >= 4 pixels, got {size}")
    if channels is not None and channels < 1:
        raise InputError(f"channels must be None (grey) or >= 1, got {channels}")
    seeds = np.random.SeedSequence(seed).spawn(3)
    camera = default_camera(size) if camera is None else camera
    h = w = size

    geo = {"seed": int(seeds[0].generate_state(1)[0])} if scene == "heightfield" else {}
    surf = GEOMETRIES[scene](camera, h, w, **geo)
    if not surf.mask.any():
        raise InputError(f"the {scene!r} object is not in view of the camera; use the default camera or move it")
    a_map = ALBEDOS[albedo](h, w, channels=channels, rng=np.random.default_rng(seeds[1]))
    lobe = REFLECTANCES[reflectance]
    material = Material(a_map, specular if lobe != "none" else 0.0, shininess, ambient=ambient, lobe=lobe)
    target = (0.0, 0.0, OBJECT_DEPTH)
    lights = ring_rig(num_lights, light_distance, light_polar_deg, target, kind=light_type, radius=light_radius)
    visibility = cast_shadows(camera, surf.depth, surf.mask, lights) if shadows else None

    params = SceneParams(jnp.asarray(surf.depth), material, lights, jnp.ones(num_lights))
    clean = np.asarray(
        render(params, camera, jnp.asarray(surf.mask), None if visibility is None else jnp.asarray(visibility))
    )
    images = add_noise(clean, noise, noise_kind, np.random.default_rng(seeds[2]))

    meta = {
        "generator": "synthetic",
        "scene": scene,
        "light": light_type,
        "reflectance": reflectance,
        "light_radius": float(light_radius),
        "light_distance": float(light_distance),
        "light_polar_deg": float(light_polar_deg),
        "num_lights": int(num_lights),
        "albedo": albedo,
        "specular": float(specular) if lobe != "none" else 0.0,
        "shininess": float(shininess),
        "ambient": float(ambient),
        "noise": float(noise),
        "noise_kind": noise_kind,
        "shadows": bool(shadows),
        "seed": int(seed),
        "size": int(size),
        "channels": channels,
        "normals_used_for_images": "finite differences of the depth map",
    }
    cast = lambda x: None if x is None else np.asarray(x, dtype)  # noqa: E731
    out = Scene(
        images=cast(images),
        mask=np.asarray(surf.mask, bool),
        camera=camera,
        lights=lights,
        valid=None,
        truth=Truth(
            depth=cast(surf.depth),
            normals=cast(surf.normals),
            albedo=cast(a_map),
            specular=None if lobe == "none" else np.full((h, w), specular, dtype),
            visibility=cast(visibility),
            material=material,
        ),
        name=f"synthetic_{scene}",
        meta=meta,
    )
    return out.validate()
