"""The ``data`` section: one schema per ``data.format``, chosen by that key (a pydantic
discriminated union), so each format lists exactly the keys it takes."""

from __future__ import annotations

import math
from typing import Annotated, Literal, Union

from pydantic import Discriminator, Field, Tag, field_validator, model_validator

from .base import StrictModel

__all__ = [
    "DataBase",
    "SyntheticData",
    "LoadedData",
    "MitsubaData",
    "DiligentData",
    "UwPsmData",
    "FolderData",
    "DATA_FORMATS",
    "NOT_FOR",
    "DataConfig",
    "data_format_tag",
    "formats_taking",
    "data_keys",
]


class DataBase(StrictModel):
    """The ``data`` keys of every format."""

    #: which schema applies (each format's class fixes it; absent: synthetic)
    format: str = "synthetic"
    #: the camera-to-object distance along the optical axis, roughly (e.g. measured with a
    #: ruler), in the lights' units; none: estimated from the images under near lights
    working_distance: float | None = Field(None, gt=0.0)
    #: block-average the images (and mask, camera, truth) by this factor
    downsample: int = Field(1, ge=1)
    #: raw values at or above it (any channel) carry no residual: loaded data marks them on the
    #: raw values, before the camera response is undone; synthetic images are their own raw values
    saturation: float | None = Field(None, gt=0.0)


class SyntheticData(DataBase):
    """``format: synthetic``: a generated scene with exact ground truth.  Every key but the
    shared ones (:class:`DataBase`) is a parameter of :func:`sfs_jax.synthetic.make_scene`
    of the same name and default (:meth:`scene_options`)."""

    format: Literal["synthetic"] = "synthetic"
    scene: Literal["sphere", "plane", "heightfield", "vase", "ramp"] = "sphere"
    size: int = Field(64, ge=8, le=4096)
    num_lights: int = Field(8, ge=1, le=512)
    #: the generator's light type (the model fitted to it is ``model.light``)
    light_type: Literal["directional", "point", "spot", "sphere", "disc"] = "point"
    light_radius: float = Field(0.0, ge=0.0)
    light_distance: float = Field(5.0, gt=0.0)
    light_polar_deg: float = Field(40.0, ge=0.0, lt=90.0)
    reflectance: Literal["lambert", "blinn_phong", "phong"] = "lambert"
    specular: float = Field(0.5, ge=0.0)
    shininess: float = Field(30.0, gt=0.0)
    ambient: float = Field(0.0, ge=0.0)
    albedo: Literal["uniform", "blobs", "checker"] = "uniform"
    noise: float = Field(0.0, ge=0.0)
    noise_kind: Literal["gaussian", "shot"] = "gaussian"
    shadows: bool = False
    seed: int = 0
    #: colour images of this many channels (none: grey)
    channels: int | None = Field(None, ge=1)

    def scene_options(self) -> dict:
        """The keyword arguments of :func:`sfs_jax.synthetic.make_scene` these keys give."""
        return self.model_dump(exclude=set(DataBase.model_fields) | {"format"})


class LoadedData(DataBase):
    """The keys of every format read from ``path``."""

    #: the data set's folder (relative to the working folder, or else to the config file's)
    path: str | None = None
    #: camera response of loaded data: a number g (the files store I^(1/g), so I = c^g) or "srgb";
    #: the loaders mark saturation (``saturation``) on the raw values first, then linearise
    gamma: float | Literal["srgb"] | None = None
    #: or a tabulated inverse response: a text file of N (or N×C) increasing linear values at N
    #: equally spaced pixel values 0..1 (relative to the working folder, or else to ``path``)
    response: str | None = None

    @field_validator("gamma", mode="before")
    @classmethod
    def _gamma(cls, v):
        if v is None:
            return v
        if isinstance(v, str):
            if v.strip().lower() == "srgb":
                return "srgb"
            raise ValueError("data.gamma must be a number > 0 or 'srgb'")
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError("data.gamma must be a number > 0 or 'srgb'")
        if not (math.isfinite(v) and v > 0):
            raise ValueError("data.gamma must be a finite number > 0 (the files store I^(1/gamma), so I = c^gamma)")
        return float(v)

    @field_validator("response")
    @classmethod
    def _response(cls, v):
        if v is not None and not v.strip():
            raise ValueError("data.response must be the path of a response table (text file), not empty")
        return v

    @model_validator(mode="after")
    def _path_needed(self):
        if not self.path:
            raise ValueError(f"data.path is required for format {self.format!r}: give the folder of the data set")
        if self.gamma is not None and self.response is not None:
            raise ValueError("give data.gamma or data.response, not both (each undoes the camera response)")
        return self


class MitsubaData(LoadedData):
    """``format: mitsuba``: a scene folder written by ``render_mitsuba.py`` (:mod:`sfs_jax.io.mitsuba`)."""

    format: Literal["mitsuba"] = "mitsuba"
    #: colour renders: "mean" grey images (the channel mean), "rgb" three channels
    channels_mode: Literal["mean", "rgb"] = "mean"
    #: the renderer's ground-truth shadow.npy / coverage.npy leave shadowed / partly covered
    #: pixels out of the fit (forward-model checks only: a capture has neither)
    truth_shadow_mask: bool = False
    truth_coverage_mask: bool = False


class DiligentData(LoadedData):
    """``format: diligent``: a DiLiGenT-layout object folder (:mod:`sfs_jax.io.diligent`)."""

    format: Literal["diligent"] = "diligent"
    #: images to leave out: 0-based indices or file names
    skip: list[int | str] = []


class UwPsmData(LoadedData):
    """``format: uw_psm``: one object of the UW photometric-stereo images (:mod:`sfs_jax.io.uw_psm`)."""

    format: Literal["uw_psm"] = "uw_psm"
    #: the object's name (e.g. gray, cat, owl)
    object: str | None = None

    @model_validator(mode="after")
    def _object_needed(self):
        if not self.object:
            raise ValueError("data.object is required for format 'uw_psm': name the object (e.g. gray, cat, owl)")
        return self


class FolderData(LoadedData):
    """``format: folder``: images and a YAML/JSON light file (:mod:`sfs_jax.io.folder`)."""

    format: Literal["folder"] = "folder"
    #: the object mask: a mask image (white = object; relative to the working folder, or else to
    #: ``path``), ``auto`` (computed from the images, :func:`sfs_jax.preprocess.auto_mask`) or
    #: ``none`` (every pixel); unset: the light file's ``mask``, else mask.png, else ``auto`` with
    #: a notice
    mask: str | None = None
    #: the camera's intrinsics file: K as 3×3 text, OpenCV FileStorage .yaml/.yml/.xml or COLMAP
    #: cameras.txt (:mod:`sfs_jax.io.intrinsics`; relative to the working folder, or else to
    #: ``path``), for a light file without ``camera``; a size in the file must be the images'
    intrinsics: str | None = None

    @field_validator("mask", "intrinsics")
    @classmethod
    def _not_empty(cls, v, info):
        if v is not None and not v.strip():
            raise ValueError(f"data.{info.field_name} must not be empty: give a file (or leave the key out)")
        if info.field_name == "mask" and v is not None and v.strip().lower() in ("auto", "none"):
            return v.strip().lower()
        return v


#: ``data.format`` → its schema
DATA_FORMATS: dict[str, type[DataBase]] = {
    "synthetic": SyntheticData,
    "mitsuba": MitsubaData,
    "diligent": DiligentData,
    "uw_psm": UwPsmData,
    "folder": FolderData,
}

#: why a key of one format does not apply to another: (key, format given) → the reason
NOT_FOR = {
    ("gamma", "synthetic"): "synthetic images are rendered linear",
    ("response", "synthetic"): "synthetic images are rendered linear",
    ("truth_shadow_mask", None): "it reads a Mitsuba render's ground truth",
    ("truth_coverage_mask", None): "it reads a Mitsuba render's ground truth",
}


def data_format_tag(value) -> str | None:
    """The ``data`` schema's tag: its ``format``, ``synthetic`` where none is given."""
    fmt = value.get("format", "synthetic") if isinstance(value, dict) else getattr(value, "format", None)
    return fmt if isinstance(fmt, str) else None


def formats_taking(key: str) -> list[str]:
    return [f for f, cls in DATA_FORMATS.items() if key in cls.model_fields]


def data_keys(fmt: str) -> set[str] | None:
    """The ``data`` keys format ``fmt`` takes (None for an unknown format)."""
    cls = DATA_FORMATS.get(fmt)
    return None if cls is None else set(cls.model_fields)


DataConfig = Annotated[
    Union[tuple(Annotated[cls, Tag(fmt)] for fmt, cls in DATA_FORMATS.items())],  # type: ignore[valid-type]
    Discriminator(
        data_format_tag,
        custom_error_type="data_format",
        custom_error_message=f"data.format must be one of {', '.join(DATA_FORMATS)}",
    ),
]
"""The ``data`` section: :class:`SyntheticData` (the default), :class:`MitsubaData`,
:class:`DiligentData`, :class:`UwPsmData` or :class:`FolderData`, chosen by ``data.format``."""
