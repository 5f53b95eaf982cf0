"""YAML run configuration, validated with pydantic: unknown keys are errors, and every error
names the key, the bad value and what is allowed.

Sections: ``data`` (where the images come from: one schema per ``data.format``), ``camera``
(overrides), ``model`` (light and reflectance models), ``fit`` (start, refinement, solver,
stages), ``loss`` (robust-loss and prior weights), ``render`` (for ``sfs-jax render``),
``output``, ``depth_prior`` (optional sparse known depths).

This module loads no JAX: parsing a YAML file does not load the model.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    ValidationError,
    field_validator,
    model_validator,
)

from .variables import ALL_VARS

__all__ = [
    "Config",
    "ConfigError",
    "load_config",
    "config_from_dict",
    "apply_overrides",
    "format_error",
    "StrictModel",
    "FREE_VARIABLES",
    "SOLVERS",
    "DATA_FORMATS",
    "data_keys",
    "DataConfig",
    "SyntheticData",
    "MitsubaData",
    "DiligentData",
    "UwPsmData",
    "FolderData",
    "RENAMED_KEYS",
]

FREE_VARIABLES = ALL_VARS  # the fit variables of sfs_jax.energy (names from sfs_jax.variables)
SOLVERS = ("lm", "lm_generic", "gauss_newton", "dogleg", "jaxopt_lm", "scipy_trf")

#: keys that were renamed: old spelling → (new spelling, how to migrate)
RENAMED_KEYS = {
    "data.light": ("data.light_type", "the synthetic generator's light type (model.light is the fitted light model)"),
    "fit.method": (
        "fit.refine",
        "method lm is refine: true (the default), method baseline is refine: false "
        "(the start is the result; fit.solver picks the solver)",
    ),
}


class ConfigError(ValueError):
    """A configuration problem, with a one-line message naming the key and the fix."""


class StrictModel(BaseModel):
    """A config section: unknown keys are errors, assignments are validated."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)


# --------------------------------------------------------------------------- data: one schema per format


class DataBase(StrictModel):
    """The ``data`` keys of every format."""

    #: which schema applies (each format's class fixes it; absent: synthetic)
    format: str = "synthetic"
    #: the camera-to-object distance along the optical axis, roughly (e.g. measured with a
    #: ruler), in the lights' units; none: estimated from the images under near lights
    working_distance: float | None = Field(None, gt=0.0, allow_inf_nan=False)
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


#: ``data.format`` → its schema
DATA_FORMATS: dict[str, type[DataBase]] = {
    "synthetic": SyntheticData,
    "mitsuba": MitsubaData,
    "diligent": DiligentData,
    "uw_psm": UwPsmData,
    "folder": FolderData,
}

#: why a key of one format does not apply to another: (key, format given) → the reason
_NOT_FOR = {
    ("gamma", "synthetic"): "synthetic images are rendered linear",
    ("response", "synthetic"): "synthetic images are rendered linear",
    ("truth_shadow_mask", None): "it reads a Mitsuba render's ground truth",
    ("truth_coverage_mask", None): "it reads a Mitsuba render's ground truth",
}


def _data_format(value) -> str | None:
    """The ``data`` schema's tag: its ``format``, ``synthetic`` where none is given."""
    fmt = value.get("format", "synthetic") if isinstance(value, dict) else getattr(value, "format", None)
    return fmt if isinstance(fmt, str) else None


def _formats_taking(key: str) -> list[str]:
    return [f for f, cls in DATA_FORMATS.items() if key in cls.model_fields]


def data_keys(fmt: str) -> set[str] | None:
    """The ``data`` keys format ``fmt`` takes (None for an unknown format)."""
    cls = DATA_FORMATS.get(fmt)
    return None if cls is None else set(cls.model_fields)


DataConfig = Annotated[
    Union[tuple(Annotated[cls, Tag(fmt)] for fmt, cls in DATA_FORMATS.items())],  # type: ignore[valid-type]
    Discriminator(
        _data_format,
        custom_error_type="data_format",
        custom_error_message=f"data.format must be one of {', '.join(DATA_FORMATS)}",
    ),
]
"""The ``data`` section: :class:`SyntheticData` (the default), :class:`MitsubaData`,
:class:`DiligentData`, :class:`UwPsmData` or :class:`FolderData`, chosen by ``data.format``."""


class CameraConfig(StrictModel):
    """Overrides of the camera the data came with (synthetic: replaces the default camera)."""

    model: Literal["pinhole", "orthographic"] | None = None
    fx: float | None = Field(None, gt=0)
    fy: float | None = Field(None, gt=0)
    cx: float | None = None
    cy: float | None = None
    scale: float | None = Field(None, gt=0)


class ModelConfig(StrictModel):
    """``auto`` (light, reflectance) picks the simplest member of the family that predicts
    held-out images as well as a richer one (:mod:`sfs_jax.fitting.selection`)."""

    light: Literal["directional", "point", "spot", "sphere", "disc", "polygon", "data", "auto"] = "data"
    reflectance: Literal["lambert", "blinn_phong", "phong", "auto"] = "lambert"
    #: auto: a richer model is kept when it lowers the held-out error by more than this fraction
    min_improvement: float = Field(0.05, gt=0.0, lt=1.0)
    #: auto: every n-th image (from image 1) is held out while choosing (fewer than 4 images: none)
    held_out_every: int = Field(4, ge=2)
    #: auto: the light's direction may vary this much over the object before a point model is needed
    directional_tolerance_deg: float = Field(1.0, gt=0.0)
    #: uniform: one albedo (per channel) for the whole object; auto: chosen (uniform ⊂ per pixel)
    albedo: Literal["per_pixel", "uniform", "auto"] = "per_pixel"
    #: colour images: "rgb" an albedo per channel; "grey" one albedo for every channel (a grey
    #: object under white lights: the prediction is the same in each channel); auto: chosen
    #: (grey ⊂ RGB).  Grey images have one channel either way
    albedo_colour: Literal["rgb", "grey", "auto"] = "rgb"
    specular: Literal["global", "per_pixel"] = "global"
    light_radius_init: float = Field(0.1, gt=0.0)
    shininess_init: float = Field(20.0, gt=0.0)
    specular_init: float = Field(0.1, ge=0.0)


def yaml_switch(v):
    """A switch of "auto"/"on"/"off": YAML 1.1 reads a bare ``on``/``off`` as true/false, which
    is refused with the quoted spelling (a boolean would read as either)."""
    if isinstance(v, bool):
        word = "on" if v else "off"
        raise ValueError(f'YAML reads a bare {word} as a boolean: write "{word}" in quotes (or auto)')
    return v


class StageConfig(StrictModel):
    name: str = "stage"
    free: list[str] = ["depth", "albedo"]
    loss: Literal["l2", "geman_mcclure"] = "l2"
    eta: float | None = Field(None, gt=0)
    lambda_albedo: float | None = Field(None, ge=0)
    lambda_specular: float | None = Field(None, ge=0)
    max_steps: int | None = Field(None, ge=1)
    solver: Literal[SOLVERS] | None = None  # type: ignore[valid-type]
    rounds: int = Field(1, ge=1)
    #: a robust stage preceded by stages at larger η (graduated non-convexity): "on", "off", or
    #: "auto" (when the fit so far leaves outliers; see ``loss.gnc``)
    gnc: Literal["auto", "on", "off"] = "off"

    @field_validator("gnc", mode="before")
    @classmethod
    def _yaml_switch(cls, v):
        return yaml_switch(v)

    @field_validator("free")
    @classmethod
    def _known(cls, v):
        bad = [x for x in v if x not in FREE_VARIABLES]
        if bad:
            raise ValueError(f"unknown free variable(s) {bad}; allowed: {list(FREE_VARIABLES)}")
        if not v:
            raise ValueError("a stage needs at least one free variable")
        return v


class FitConfig(StrictModel):
    #: refine the start (``init``) by the nonlinear least-squares fit (``solver``, ``stages``);
    #: false: the start is the result (with ``init: baseline``, least-squares photometric stereo
    #: and normal integration)
    refine: bool = True
    solver: Literal[SOLVERS] = "lm"  # type: ignore[valid-type]
    init: Literal["baseline", "plane", "truth"] = "baseline"
    init_depth: float | None = Field(None, gt=0)
    baseline_iterations: int = Field(5, ge=1)
    integrator: Literal["masked_poisson", "poisson", "fft"] = "masked_poisson"
    stages: list[StageConfig] | None = None
    max_steps: int = Field(40, ge=1)
    # LM stops when a step changes the variables by < atol + rtol·|y| (rms) and the cost by
    # < atol + rtol·cost.  rtol 1e-4 / atol 1e-5 end a noise-free 128² fit after ~7 steps at the
    # error 30 more steps reach, but stop a 16² fit early along the depth-scale valley (depth
    # RMSE 2e-3 instead of 1e-5), so the defaults stay strict (benchmarks/fit_speed.py uses both)
    rtol: float = Field(1e-5, gt=0)
    atol: float = Field(1e-6, gt=0)
    cg_steps: int = Field(20, ge=1)
    cg_rtol: float = Field(3e-3, gt=0)
    multigrid: int = Field(6, ge=0)
    lambda0: float = Field(1e-3, gt=0)
    log_depth: bool = True
    dtype: Literal["float32", "float64"] = "float32"
    shadow_threshold: float | None = Field(None, ge=0)
    #: coarser pyramid levels fitted first (each half the resolution of the next; 0: off)
    coarse_to_fine: int = Field(0, ge=0, le=6)


class LossConfig(StrictModel):
    data: Literal["l2", "geman_mcclure"] = "geman_mcclure"
    eta: float = Field(0.05, gt=0)
    lambda_albedo: float = Field(0.0, ge=0)
    eta_albedo: float | None = Field(None, gt=0)
    lambda_specular: float = Field(0.0, ge=0)
    eta_specular: float | None = Field(None, gt=0)
    lambda_depth: float = Field(0.0, ge=0)
    anneal_eta: list[float] | None = None
    #: graduated smoothness: λ_albedo of the generated stages, large to small (replaces
    #: lambda_albedo there; a specular prior, lambda_specular > 0, is annealed by the same factors)
    anneal_lambda: list[float] | None = None
    relative_eta: bool = True
    #: graduated non-convexity of the generated robust stage (without anneal_eta): "auto"
    #: anneals η from 8η and 3η when more than 1 % of the L2 warm start's residuals exceed 3η
    #: (observations the model lacks, e.g. cast shadows, which can leave the L2 fit in a basin
    #: a Geman–McClure fit at η alone does not leave); "on": always; "off": never
    gnc: Literal["auto", "on", "off"] = "auto"

    @field_validator("gnc", mode="before")
    @classmethod
    def _yaml_switch(cls, v):
        return yaml_switch(v)

    @field_validator("anneal_lambda")
    @classmethod
    def _graduated(cls, v):
        if v is None:
            return v
        if not v:
            raise ValueError("loss.anneal_lambda must list at least one value (or be null)")
        if any(not (math.isfinite(x) and x >= 0) for x in v):
            raise ValueError(f"loss.anneal_lambda values must be finite and >= 0, got {v}")
        if v[0] <= 0:
            raise ValueError(f"loss.anneal_lambda must start above 0 (it anneals a prior from large to small), got {v}")
        if any(b > a for a, b in zip(v, v[1:])):
            raise ValueError(
                f"loss.anneal_lambda must be non-increasing (large to small), got {v}; "
                f"sorted: {sorted(v, reverse=True)}"
            )
        return v

    @model_validator(mode="after")
    def _anneal_pairs(self):
        if self.anneal_lambda and self.anneal_eta and len(self.anneal_lambda) != len(self.anneal_eta):
            raise ValueError(
                f"loss.anneal_lambda ({len(self.anneal_lambda)} values) and loss.anneal_eta "
                f"({len(self.anneal_eta)} values) pair stage by stage: give both the same length"
            )
        return self


class DepthPriorConfig(StrictModel):
    """The partial-depth prior: sparse known depths (camera-frame z, the fit's units) pulling the
    fitted depth by Σ weight·w_i·(z_i − ẑ_i)².  Either ``path`` (an (H, W) ``.npy`` of the image
    files' size, NaN or 0 where unknown, with optional ``weights``) or ``fraction`` (samples of
    the ground-truth depth: synthetic data or data with a true depth map, for demos and tests)."""

    path: str | None = None
    #: an (H, W) ``.npy`` of per-pixel confidences >= 0 (default 1 at every known depth)
    weights: str | None = None
    #: overall weight of the prior residuals (per known pixel, against one pixel's data residuals)
    weight: float = Field(100.0, gt=0)
    fraction: float | None = Field(None, gt=0, le=1)
    #: standard deviation of Gaussian noise added to the sampled depths (fraction only)
    noise: float = Field(0.0, ge=0)
    seed: int = 0

    @model_validator(mode="after")
    def _one_source(self):
        if (self.path is None) == (self.fraction is None):
            raise ValueError(
                "depth_prior needs exactly one of path (a .npy depth map, NaN where unknown) "
                "and fraction (samples of the true depth)"
            )
        if self.weights is not None and self.path is None:
            raise ValueError("depth_prior.weights goes with depth_prior.path (sampled depths all weigh 1)")
        if self.path is not None and self.noise > 0:
            raise ValueError("depth_prior.noise applies to fraction sampling, not to a loaded depth_prior.path")
        return self


class RenderConfig(StrictModel):
    geometry: Literal["synthetic", "ground_truth"] = "synthetic"


class OutputConfig(StrictModel):
    dir: str = "runs/fit"
    overwrite: bool = False
    png: bool = True
    ply: bool = True


class Config(StrictModel):
    data: DataConfig = SyntheticData()
    camera: CameraConfig = CameraConfig()
    model: ModelConfig = ModelConfig()
    fit: FitConfig = FitConfig()
    loss: LossConfig = LossConfig()
    render: RenderConfig = RenderConfig()
    output: OutputConfig = OutputConfig()
    depth_prior: DepthPriorConfig | None = None

    @model_validator(mode="after")
    def _auto_builds_its_stages(self):
        auto = "auto" in (self.model.light, self.model.reflectance, self.model.albedo, self.model.albedo_colour)
        if auto and self.fit.stages:
            raise ValueError(
                "model.light/reflectance/albedo/albedo_colour 'auto' builds its own stages for each candidate model: "
                "remove fit.stages, or name the model (e.g. model.light: point)"
            )
        if self.loss.anneal_lambda and self.fit.stages:
            raise ValueError(
                "loss.anneal_lambda generates the stages, but fit.stages declares them: remove "
                "fit.stages, or give each declared stage its lambda_albedo instead"
            )
        return self


def _data_loc(loc: tuple) -> tuple[tuple, str | None]:
    """An error location without the ``data`` union's tag, and that tag (the format)."""
    if len(loc) > 1 and loc[0] == "data" and loc[1] in DATA_FORMATS:
        return (loc[0],) + tuple(loc[2:]), loc[1]
    return tuple(loc), None


def _foreign_key(key: str, fmt: str) -> str | None:
    """Why ``data.<key>`` is wrong for format ``fmt``, where another format takes it."""
    takes = _formats_taking(key)
    if not takes:
        return None
    which = f"format {takes[0]}" if len(takes) == 1 else "formats " + ", ".join(takes)
    why = _NOT_FOR.get((key, fmt)) or _NOT_FOR.get((key, None))
    return f"data.{key} is not an option of format {fmt!r}: it applies to {which} only" + (f" ({why})" if why else "")


def format_error(err: ValidationError, source: str) -> str:
    """A pydantic error as one line: each problem names the key, the value and the fix."""
    lines = []
    for e in err.errors():
        loc, fmt = _data_loc(e["loc"])
        key = ".".join(str(p) for p in loc)
        if e["type"] == "extra_forbidden":
            if key in RENAMED_KEYS:
                new, how = RENAMED_KEYS[key]
                lines.append(f"{source}: {key} was renamed {new}: {how}")
            elif fmt is not None and len(loc) == 2 and (foreign := _foreign_key(str(loc[1]), fmt)):
                lines.append(f"{source}: {foreign}")
            else:
                lines.append(
                    f"{source}: unknown key '{key}' (check the spelling; docs/configuration.md lists every key)"
                )
        else:
            val = e.get("input")
            val = "" if isinstance(val, dict) else f" (got {val!r})"
            msg = e["msg"].removeprefix("Value error, ")
            if e["type"] == "data_format":
                given = e.get("input")
                msg, val = (
                    (msg, f" (got {given.get('format')!r})")
                    if isinstance(given, dict)
                    else ("must be a mapping of data keys (format, ...)", val)
                )
            lines.append(f"{source}: {key or 'config'}: {msg}{val}")
    return "; ".join(lines)


def _parse_value(text: str) -> Any:
    return yaml.safe_load(text) if text != "" else ""


def apply_overrides(raw: dict, overrides: list[str]) -> dict:
    """Apply ``key.sub=value`` overrides (values parsed as YAML) to a copy of a raw config dict.

    ``data.format=F`` switching to another format drops the ``data`` keys given so far that
    format F does not take (the file's options of its own format); later overrides are checked."""
    raw = copy.deepcopy(dict(raw or {}))
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected key.sub=value")
        key, value = item.split("=", 1)
        parts = key.strip().split(".")
        node = raw
        for p in parts[:-1]:
            nxt = node.get(p)
            if not isinstance(nxt, dict):
                nxt = {}
                node[p] = nxt
            node = nxt
        value = _parse_value(value)
        if parts == ["data", "format"] and isinstance(value, str) and value != _data_format(node):
            takes = data_keys(value)
            for k in [k for k in node if takes is not None and k not in takes]:
                del node[k]
        node[parts[-1]] = value
    return raw


def config_from_dict(raw: dict, source: str = "config") -> Config:
    try:
        return Config.model_validate(raw or {})
    except ValidationError as err:
        raise ConfigError(format_error(err, source)) from None


def read_yaml_mapping(
    path, what: str = "config file", example: str = "configs/fit/", sections: str = "sections (data, model, fit, ...)"
) -> dict:
    """A YAML file's top-level mapping, or a one-line ConfigError naming the file and the fix."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{what} {str(path)!r} not found: give the path of a YAML file (see {example})")
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: the top level must be a mapping of {sections}")
    return raw


def load_config(path, overrides: list[str] | None = None) -> Config:
    """Read and validate a YAML config; ``overrides`` are ``key.sub=value`` strings."""
    path = Path(path)
    raw = read_yaml_mapping(path)
    raw = apply_overrides(raw, overrides or [])
    cfg = config_from_dict(raw, str(path))
    data_path = getattr(cfg.data, "path", None)
    if data_path and not Path(data_path).is_absolute():
        # data paths are relative to the config file's folder unless they exist as given
        cand = (path.parent / data_path).resolve()
        if not Path(data_path).exists() and cand.exists():
            cfg.data.path = str(cand)
    dp = cfg.depth_prior
    for key in ("path", "weights"):
        given = getattr(dp, key, None) if dp is not None else None
        if given and not Path(given).is_absolute() and not Path(given).exists():
            cand = (path.parent / given).resolve()
            if cand.exists():
                setattr(dp, key, str(cand))
    return cfg
