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
    "DEMO_CONFIG",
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

#: the demo config, shipped with the package (``sfs-jax fit --demo``): a generated scene
DEMO_CONFIG = Path(__file__).with_name("demo.yaml")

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


def _blame(key: str, source: str, overrides: dict[str, str] | None) -> str:
    """Where the value at ``key`` came from: the ``--set`` item that set it (or a key above it),
    the file with the items that set keys below it, or the file."""
    if not overrides:
        return source
    parts = key.split(".") if key else []
    for n in range(len(parts), 0, -1):
        item = overrides.get(".".join(parts[:n]))
        if item is not None:
            return f"--set {item!r}"
    below = [item for k, item in overrides.items() if not key or k.startswith(key + ".")]
    return f"{source} with " + ", ".join(f"--set {item!r}" for item in below) if below else source


def _printable(text: str) -> str:
    """``text`` with its control characters escaped (a key or path stays one line)."""
    return text if text.isprintable() else text.encode("unicode_escape").decode("ascii")


def format_error(err: ValidationError, source: str, overrides: dict[str, str] | None = None) -> str:
    """A pydantic error as one line: each problem names the key, the value and the fix, and
    where it came from: ``source`` (the file), or the ``--set`` item that gave the value
    (``overrides``: dotted key → ``key=value`` item)."""
    lines = []
    for e in err.errors():
        loc, fmt = _data_loc(e["loc"])
        dotted = ".".join(str(p) for p in loc)
        source_of = _blame(dotted, _printable(str(source)), overrides)
        key = _printable(dotted)
        if e["type"] == "extra_forbidden":
            if key in RENAMED_KEYS:
                new, how = RENAMED_KEYS[key]
                lines.append(f"{source_of}: {key} was renamed {new}: {how}")
            elif fmt is not None and len(loc) == 2 and (foreign := _foreign_key(str(loc[1]), fmt)):
                lines.append(f"{source_of}: {foreign}")
            else:
                lines.append(
                    f"{source_of}: unknown key '{key}' (check the spelling; docs/configuration.md lists every key)"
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
            lines.append(f"{source_of}: {key or 'config'}: {msg}{val}")
    return "; ".join(lines)


def _yaml_problem(err: yaml.YAMLError) -> str:
    """A YAML error as one phrase with its place: "line L, column C: problem (context)"."""
    mark = getattr(err, "problem_mark", None)
    problem = getattr(err, "problem", None)
    if problem is None:  # a ReaderError (a character YAML does not take) has no problem_mark
        return str(err).splitlines()[0] if str(err) else type(err).__name__
    where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
    context = getattr(err, "context", None)
    cmark = getattr(err, "context_mark", None)
    if context and cmark is not None:
        context = f"{context} started at line {cmark.line + 1}, column {cmark.column + 1}"
    return f"{where}{problem}" + (f" ({context})" if context else "")


def _parse_value(text: str, item: str) -> Any:
    """The YAML value of a ``--set`` item (``""`` for an empty one)."""
    if text == "":
        return ""
    try:
        return yaml.safe_load(text)
    except (yaml.YAMLError, RecursionError) as e:
        why = _yaml_problem(e) if isinstance(e, yaml.YAMLError) else "nested too deeply"
        raise ConfigError(
            f"--set {item!r}: the value {text!r} is not valid YAML ({why}); to give it as a string, "
            f"put it in quotes: --set '{item.split('=', 1)[0]}=\"...\"'"
        ) from None


def _index(node: list, part: str, where: str, item: str) -> int:
    """The list index ``part`` of the list at ``where``, or a one-line ConfigError."""
    n, where = len(node), _printable(where)
    if not (part.isascii() and part.isdigit()):
        raise ConfigError(
            f"--set {item!r}: {where} is a list of {n} item(s), so the key after it must be an item "
            f"index 0..{n - 1}, not {part!r}"
        )
    i = int(part)
    if i >= n:
        raise ConfigError(
            f"--set {item!r}: {where} has {n} item(s): index {i} is out of range"
            + (f" (0..{n - 1})" if n else "; give the whole list instead")
        )
    return i


def _apply(raw: dict, overrides: list[str]) -> tuple[dict, dict[str, str]]:
    """:func:`apply_overrides`, and the dotted key each ``--set`` item set → that item."""
    raw = copy.deepcopy(dict(raw or {}))
    origin: dict[str, str] = {}
    for item in overrides or []:
        if not isinstance(item, str) or "=" not in item:
            raise ConfigError(f"--set {item!r}: expected key.sub=value")
        key, text = item.split("=", 1)
        parts = [p.strip() for p in key.strip().split(".")]
        if "" in parts:
            raise ConfigError(f"--set {item!r}: the key {key.strip()!r} has an empty part; expected key.sub=value")
        node: dict | list = raw
        for depth, p in enumerate(parts[:-1]):
            if isinstance(node, list):
                i = _index(node, p, ".".join(parts[:depth]), item)
                nxt = node[i]
            else:
                i, nxt = p, node.get(p)
            if not isinstance(nxt, (dict, list)):  # a missing or scalar node becomes a mapping
                after = parts[depth + 1]
                if after.isascii() and after.isdigit():
                    where = _printable(".".join(parts[: depth + 1]))
                    raise ConfigError(
                        f"--set {item!r}: {where} is not a list in the config, so it has no item {after}; "
                        f"give the whole list instead (e.g. --set '{where}=[...]')"
                    )
                nxt = {}
                node[i] = nxt
            node = nxt
        value = _parse_value(text, item)
        if isinstance(node, list):
            node[_index(node, parts[-1], ".".join(parts[:-1]), item)] = value
        else:
            if parts == ["data", "format"] and isinstance(value, str) and value != data_format_tag(node):
                takes = data_keys(value)
                for k in [k for k in node if takes is not None and k not in takes]:
                    del node[k]
            node[parts[-1]] = value
        dotted = ".".join(parts)
        origin = {k: v for k, v in origin.items() if not k.startswith(dotted + ".")}  # replaced below this key
        origin[dotted] = item
    return raw, origin


def apply_overrides(raw: dict, overrides: list[str]) -> dict:
    """Apply ``key.sub=value`` overrides (values parsed as YAML) to a copy of a raw config dict.

    A numeric part indexes a list: ``fit.stages.0.max_steps=3`` sets item 0 of ``fit.stages``
    (an index out of range, or a number after a key that holds no list, is an error).
    ``data.format=F`` switching to another format drops the ``data`` keys given so far that
    format F does not take (the file's options of its own format); later overrides are checked."""
    return _apply(raw, overrides)[0]


def config_from_dict(raw: dict, source: str = "config", overrides: dict[str, str] | None = None) -> Config:
    """Validate a raw config; a problem raises a one-line :class:`ConfigError` naming ``source``,
    or the ``--set`` item behind it (``overrides``: dotted key → item, as :func:`_apply` gives)."""
    try:
        return Config.model_validate(raw or {})
    except ValidationError as err:
        raise ConfigError(format_error(err, source, overrides)) from None


def read_yaml_mapping(
    path,
    what: str = "config file",
    example: str = "configs/fit/",
    sections: str = "sections (data, model, fit, ...)",
    empty: str | None = None,
) -> dict:
    """A YAML file's top-level mapping, or a one-line ConfigError naming the file and the fix.

    Refused: a missing file, one that is not UTF-8 text, invalid YAML (with its line and column),
    an empty file (or one of comments only; ``empty`` says what to give instead) and a top level
    that is not a mapping."""
    path = Path(path)
    name = _printable(str(path))
    if not path.is_file():
        raise ConfigError(f"{what} {str(path)!r} not found: give the path of a YAML file (see {example})")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ConfigError(f"{name}: the {what} cannot be read ({e.strerror or e})") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise ConfigError(
            f"{name}: not a text YAML file (byte 0x{data[e.start]:02x} at offset {e.start} is not UTF-8); "
            f"give the {what} as YAML text (see {example})"
        ) from None
    if "\x00" in text:
        raise ConfigError(f"{name}: not a text YAML file (it holds NUL bytes); give the {what} as YAML text")
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(f"{name}: not valid YAML at {_yaml_problem(e)}") from None
    except RecursionError:
        raise ConfigError(f"{name}: not valid YAML (nested too deeply)") from None
    if raw is None:
        raise ConfigError(f"{name}: the {what} is empty: " + (empty or f"give its {sections} (see {example})"))
    if not isinstance(raw, dict):
        raise ConfigError(f"{name}: the top level must be a mapping of {sections}")
    return raw


def load_config(path, overrides: list[str] | None = None) -> Config:
    """Read and validate a YAML config; ``overrides`` are ``key.sub=value`` strings.

    An empty file is refused (from Python, :func:`config_from_dict` of ``{}`` is all defaults);
    a problem caused by an override names its ``--set`` item."""
    path = Path(path)
    raw = read_yaml_mapping(
        path,
        empty="give at least a data section (sfs-jax fit --demo runs the packaged example, sfs_jax/config/demo.yaml)",
    )
    raw, origin = _apply(raw, overrides or [])
    cfg = config_from_dict(raw, str(path), origin)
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
