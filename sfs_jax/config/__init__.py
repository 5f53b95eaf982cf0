"""YAML run configuration, validated with pydantic: unknown keys are errors, and every error
names the key, the bad value and what is allowed.

Sections: ``data`` (where the images come from: one schema per ``data.format``,
:mod:`.data`), ``camera`` (overrides), ``model`` (light and reflectance models), ``fit``
(start, refinement, solver, stages), ``loss`` (robust-loss and prior weights), ``render`` (for
``sfs-jax render``), ``output``, ``depth_prior`` (optional sparse known depths) (:mod:`.sections`).
This module joins them into :class:`Config` and reads YAML files and ``--set`` overrides.

This package loads no JAX: parsing a YAML file does not load the model.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError, model_validator

from .base import ConfigError, StrictModel
from .data import (
    DATA_FORMATS,
    NOT_FOR,
    DataConfig,
    DiligentData,
    FolderData,
    MitsubaData,
    SyntheticData,
    UwPsmData,
    data_format_tag,
    data_keys,
    formats_taking,
)
from .sections import (
    FREE_VARIABLES,
    SOLVERS,
    CameraConfig,
    DepthPriorConfig,
    FitConfig,
    LossConfig,
    ModelConfig,
    OutputConfig,
    RenderConfig,
    StageConfig,
    yaml_switch,
)

__all__ = [
    "Config",
    "ConfigError",
    "load_config",
    "config_from_dict",
    "apply_overrides",
    "format_error",
    "read_yaml_mapping",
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
    "CameraConfig",
    "ModelConfig",
    "StageConfig",
    "FitConfig",
    "LossConfig",
    "DepthPriorConfig",
    "RenderConfig",
    "OutputConfig",
    "yaml_switch",
]

#: keys that were renamed: old spelling → (new spelling, how to migrate)
RENAMED_KEYS = {
    "data.light": ("data.light_type", "the synthetic generator's light type (model.light is the fitted light model)"),
    "fit.method": (
        "fit.refine",
        "method lm is refine: true (the default), method baseline is refine: false "
        "(the start is the result; fit.solver picks the solver)",
    ),
}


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
    takes = formats_taking(key)
    if not takes:
        return None
    which = f"format {takes[0]}" if len(takes) == 1 else "formats " + ", ".join(takes)
    why = NOT_FOR.get((key, fmt)) or NOT_FOR.get((key, None))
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
        if parts == ["data", "format"] and isinstance(value, str) and value != data_format_tag(node):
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
