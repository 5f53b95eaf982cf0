"""The rig description (``sfs-jax rig RIG.yaml``, see ``configs/rig/ring.yaml``): its pydantic
models, validation and loading.  Imports no JAX, so that a rig file's errors answer at once."""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field, ValidationError, model_validator

from ...config import ConfigError, StrictModel, format_error, read_yaml_mapping
from ...errors import InputError

__all__ = [
    "RigLight",
    "RigRing",
    "RigObject",
    "RigCamera",
    "RigAnalysis",
    "RigConfig",
    "rig_from_dict",
    "load_rig",
]


def _check_light(kind: str, radius: float, falloff):
    """Impossible light parameters → ValueError naming the fix."""
    if kind in ("sphere", "disc") and not radius > 0:
        raise InputError(f"a {kind} light needs radius > 0 (got {radius}); use type: point for R = 0")
    if kind == "point" and radius != 0:
        raise InputError(f"a point light has no radius (got {radius}); use type: sphere or disc")
    if kind == "disc" and falloff is not None:
        raise InputError(
            "a disc light emits as a Lambertian panel (its falloff is the emitter cosine); "
            "remove 'falloff' or use type: sphere"
        )


class RigLight(StrictModel):
    """One light of a rig, camera frame (OpenCV: x right, y down, z forward), scene units."""

    type: Literal["sphere", "disc", "point"]
    position: tuple[float, float, float]
    radius: float = 0.0
    intensity: float | None = Field(None, gt=0.0)  # default: squared distance to the object centre
    axis: tuple[float, float, float] | None = None  # default: towards the object centre
    falloff: float | None = Field(None, ge=0.0)  # emission exponent e of max(-l·S, 0)^e (sphere/point)

    @model_validator(mode="after")
    def _check(self):
        _check_light(self.type, self.radius, self.falloff)
        if self.axis is not None and not any(self.axis):
            raise InputError("axis must be a non-zero vector")
        return self


class RigRing(StrictModel):
    """K lights of one type on a ring around the optical axis (:func:`sfs_jax.synthetic.ring_positions`),
    ``distance`` from the object centre at ``polar_deg`` from the axis, aimed at the object."""

    type: Literal["sphere", "disc", "point"] = "sphere"
    num_lights: int = Field(8, ge=1, le=64)
    distance: float = Field(..., gt=0.0)
    polar_deg: float = Field(40.0, ge=0.0, lt=90.0)
    radius: float = 0.0
    intensity: float | None = Field(None, gt=0.0)
    falloff: float | None = Field(None, ge=0.0)
    azimuth0_deg: float = 0.0

    @model_validator(mode="after")
    def _check(self):
        _check_light(self.type, self.radius, self.falloff)
        return self


class RigObject(StrictModel):
    """The object: a ball of ``radius`` centred ``distance`` in front of the camera (on its axis)."""

    distance: float = Field(..., gt=0.0)
    radius: float = Field(..., gt=0.0)

    @model_validator(mode="after")
    def _check(self):
        if self.radius >= self.distance:
            raise InputError(
                f"object radius {self.radius} must be below its distance {self.distance} "
                "(the camera would be inside it)"
            )
        return self


class RigCamera(StrictModel):
    """The camera of the synthetic fit: ``size``² pixels; ``fx`` (pixels) default: the object's
    image radius is 40 % of the image."""

    size: int = Field(32, ge=8, le=256)
    fx: float | None = Field(None, gt=0.0)


class RigAnalysis(StrictModel):
    tolerance_deg: float = Field(0.5, gt=0.0)  # the point model is good enough below this fit error
    max_steps: int = Field(30, ge=1)
    solver: Literal["lm", "lm_generic", "scipy_trf"] = "lm"
    area_fit: bool = True  # also fit with the true area model, for contrast
    effective_fit: bool = True  # also fit with the effective point lights
    albedo: float = Field(0.7, gt=0.0)


class RigConfig(StrictModel):
    lights: list[RigLight] | None = None
    ring: RigRing | None = None
    object: RigObject
    camera: RigCamera = RigCamera()
    analysis: RigAnalysis = RigAnalysis()

    @model_validator(mode="after")
    def _check(self):
        if (self.lights is None) == (self.ring is None):
            raise InputError("give exactly one of 'lights' (a list) or 'ring' (a generator)")
        if self.lights is not None and not self.lights:
            raise InputError("'lights' is empty: list at least one light")
        for i, (dist, radius, typ) in enumerate(_centre_distances(self)):
            gap = dist - radius - self.object.radius
            if gap <= 0:
                raise InputError(
                    f"light {i} ({typ}, radius {radius}) overlaps the object (ball of radius "
                    f"{self.object.radius} at distance {self.object.distance}): move it further away"
                )
        return self


def _centre_distances(rig: RigConfig) -> list:
    """(distance of the light's centre from the object centre, radius, type) per light; a
    ring's lights are all ``ring.distance`` from it (the ring is centred on the object)."""
    if rig.ring is not None:
        r = rig.ring
        return [(r.distance, r.radius, r.type)] * r.num_lights
    centre = np.array([0.0, 0.0, rig.object.distance])
    return [(float(np.linalg.norm(np.asarray(l.position, float) - centre)), l.radius, l.type) for l in rig.lights]


def rig_from_dict(raw: dict, source: str = "rig") -> RigConfig:
    """Validate a rig description; problems raise :class:`~sfs_jax.config.ConfigError` with one
    line naming the key (unknown keys are errors)."""
    try:
        return RigConfig.model_validate(raw or {})
    except ValidationError as err:
        raise ConfigError(format_error(err, source)) from None


def load_rig(path) -> RigConfig:
    """Read and validate a rig YAML file (see ``configs/rig/ring.yaml``)."""
    raw = read_yaml_mapping(
        path, "rig file", "configs/rig/ring.yaml", "keys (lights or ring, object, camera, analysis)"
    )
    return rig_from_dict(raw, str(path))
