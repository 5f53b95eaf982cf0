"""Config validation: unknown keys, wrong types and impossible values are one-line errors."""

import ast
from pathlib import Path

import pytest
import yaml

from sfs_jax.config import (
    DATA_FORMATS,
    DEMO_CONFIG,
    RENAMED_KEYS,
    ConfigError,
    DiligentData,
    SyntheticData,
    apply_overrides,
    config_from_dict,
    load_config,
)

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_defaults_validate():
    cfg = config_from_dict({})
    assert cfg.data.format == "synthetic" and cfg.fit.solver == "lm"


@pytest.mark.parametrize(
    "raw, needle",
    [
        ({"fit": {"solvr": "lm"}}, "unknown key 'fit.solvr'"),
        ({"dat": {}}, "unknown key 'dat'"),
        ({"fit": {"solver": "newton"}}, "fit.solver"),
        ({"data": {"size": "big"}}, "data.size"),
        ({"data": {"light_radius": -1.0}}, "data.light_radius"),
        ({"loss": {"eta": 0}}, "loss.eta"),
        ({"model": {"light": "laser"}}, "model.light"),
        ({"fit": {"stages": [{"free": ["depth", "albedoo"]}]}}, "albedoo"),
        ({"data": {"format": "diligent"}}, "data.path is required"),
        ({"loss": {"gnc": "sometimes"}}, "loss.gnc"),
        ({"fit": {"stages": [{"free": ["depth"], "gnc": True}]}}, "gnc"),
    ],
)
def test_bad_config_names_key(raw, needle):
    with pytest.raises(ConfigError) as e:
        config_from_dict(raw, "run.yaml")
    msg = str(e.value)
    assert needle in msg and "\n" not in msg


def test_overrides_parse_yaml_values():
    raw = apply_overrides({"fit": {"max_steps": 3}}, ["fit.max_steps=7", "data.noise=0.01", "model.light=sphere"])
    cfg = config_from_dict(raw)
    assert cfg.fit.max_steps == 7 and cfg.data.noise == 0.01 and cfg.model.light == "sphere"
    with pytest.raises(ConfigError, match="key.sub=value"):
        apply_overrides({}, ["fit.max_steps"])


def test_load_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("fit: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad)
    lst = tmp_path / "list.yaml"
    lst.write_text("- a\n- b\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(lst)


def test_every_shipped_config_is_valid():
    from sfs_jax.apps.rig import load_rig

    paths = sorted(CONFIGS.glob("*/*.yaml")) + [DEMO_CONFIG]
    assert {p.parent.name for p in paths} == {"fit", "rig", "config"} and not list(CONFIGS.glob("*.yaml"))
    for path in paths:
        (load_rig if path.parent.name == "rig" else load_config)(path)


@pytest.mark.parametrize("value, expect", [(2.2, 2.2), (1, 1.0), (0.896, 0.896), ("srgb", "srgb"), ("sRGB", "srgb")])
def test_data_gamma_accepts_numbers_and_srgb(value, expect):
    cfg = config_from_dict({"data": {"format": "diligent", "path": "x", "gamma": value}})
    assert cfg.data.gamma == expect and cfg.data.response is None
    cfg = config_from_dict({"data": {"format": "folder", "path": "x", "response": "inv_response.txt"}})
    assert cfg.data.response == "inv_response.txt" and cfg.data.gamma is None


@pytest.mark.parametrize(
    "data, needle",
    [
        ({"gamma": -1.0}, "data.gamma"),
        ({"gamma": 0}, "data.gamma"),
        ({"gamma": float("nan")}, "data.gamma"),
        ({"gamma": float("inf")}, "data.gamma"),
        ({"gamma": "linear"}, "'srgb'"),
        ({"gamma": True}, "data.gamma"),
        ({"gamma": [2.2]}, "data.gamma"),
        ({"response": ""}, "data.response"),
        ({"response": 3}, "data.response"),
        ({"gamma": 2.2, "response": "r.txt"}, "not both"),
        ({"gama": 2.2}, "unknown key 'data.gama'"),
    ],
)
def test_data_gamma_and_response_errors(data, needle):
    with pytest.raises(ConfigError) as e:
        config_from_dict({"data": {"format": "uw_psm", "path": "x", **data}}, "run.yaml")
    msg = str(e.value)
    assert needle in msg and "\n" not in msg, msg


def test_data_gamma_is_for_loaded_data_and_settable_from_the_command_line():
    with pytest.raises(ConfigError, match="synthetic images are rendered linear"):
        config_from_dict({"data": {"gamma": 2.2}})
    raw = apply_overrides({"data": {"format": "diligent", "path": "x"}}, ["data.gamma=0.9"])
    assert config_from_dict(raw).data.gamma == 0.9
    raw = apply_overrides({"data": {"format": "diligent", "path": "x"}}, ["data.gamma=srgb"])
    assert config_from_dict(raw).data.gamma == "srgb"


# --------------------------------------------------------------------------- data: one schema per format


def _error(raw) -> str:
    with pytest.raises(ConfigError) as e:
        config_from_dict(raw, "run.yaml")
    msg = str(e.value)
    assert "\n" not in msg, msg
    return msg


def test_data_format_picks_the_schema_and_synthetic_is_the_default():
    assert isinstance(config_from_dict({}).data, SyntheticData)
    assert isinstance(config_from_dict({"data": {"size": 16}}).data, SyntheticData)
    needs = {"synthetic": {}, "uw_psm": {"path": "x", "object": "gray"}}
    for fmt, cls in DATA_FORMATS.items():
        cfg = config_from_dict({"data": {"format": fmt, **needs.get(fmt, {"path": "x"})}})
        assert type(cfg.data) is cls and cfg.data.format == fmt
        assert config_from_dict(cfg.model_dump(mode="json")) == cfg  # the written config.yaml reads back
    msg = _error({"data": {"format": "dilgent", "path": "x"}})
    assert "data.format must be one of synthetic, mitsuba, diligent, uw_psm, folder" in msg and "'dilgent'" in msg


@pytest.mark.parametrize(
    "data, needle",
    [
        (
            {"format": "diligent", "path": "x", "size": 256},
            "data.size is not an option of format 'diligent': it applies to format synthetic only",
        ),
        (
            {"format": "folder", "path": "x", "skip": [0]},
            "data.skip is not an option of format 'folder': it applies to format diligent only",
        ),
        ({"format": "mitsuba", "path": "x", "object": "cat"}, "data.object is not an option of format 'mitsuba'"),
        ({"format": "diligent", "path": "x", "channels_mode": "rgb"}, "it applies to format mitsuba only"),
        (
            {"response": "r.txt"},
            "data.response is not an option of format 'synthetic': it applies to formats "
            "mitsuba, diligent, uw_psm, folder only",
        ),
        ({"path": "x"}, "data.path is not an option of format 'synthetic'"),
        ({"format": "uw_psm", "path": "x"}, "data.object is required for format 'uw_psm'"),
        ({"format": "diligent", "path": "x", "sise": 3}, "unknown key 'data.sise'"),
    ],
)
def test_an_option_of_another_format_is_an_error_naming_key_format_and_takers(data, needle):
    assert needle in _error({"data": data})


def test_keys_every_format_takes():
    for fmt in DATA_FORMATS:
        base = {"format": fmt, "working_distance": 4.0, "downsample": 2, "saturation": 0.9}
        needs = {} if fmt == "synthetic" else {"path": "x", **({"object": "cat"} if fmt == "uw_psm" else {})}
        d = config_from_dict({"data": {**base, **needs}}).data
        assert (d.working_distance, d.downsample, d.saturation) == (4.0, 2, 0.9)


def test_data_model_copy_and_overrides_keep_working():
    cfg = config_from_dict({"data": {"size": 32}})
    small = cfg.data.model_copy(update={"size": 16})
    assert type(small) is SyntheticData and small.size == 16 and cfg.data.size == 32
    raw = apply_overrides({"data": {"format": "diligent", "path": "x"}}, ["data.skip=[0, 2]", "data.downsample=2"])
    d = config_from_dict(raw).data
    assert type(d) is DiligentData and d.skip == [0, 2] and d.downsample == 2


def test_switching_format_with_set_drops_the_old_formats_keys():
    """``--set data.format=F`` on a config of another format: the keys given so far that F does
    not take go (the file's, and earlier --set's); shared keys stay; later --set's are checked."""
    file = {"data": {"format": "synthetic", "size": 64, "light_type": "point", "downsample": 2}}
    raw = apply_overrides(file, ["data.num_lights=4", "data.format=diligent", "data.path=/x"])
    assert raw["data"] == {"format": "diligent", "downsample": 2, "path": "/x"}
    assert file["data"]["size"] == 64  # the caller's dict is left as it was
    assert type(config_from_dict(raw).data) is DiligentData
    back = apply_overrides(raw, ["data.format=synthetic", "data.size=16"])
    assert config_from_dict(back).data.size == 16 and "path" not in back["data"]
    assert "data.size is not an option of format 'diligent'" in _error(
        apply_overrides(file, ["data.format=diligent", "data.path=/x", "data.size=16"])
    )
    # no format in the file: it was synthetic
    assert apply_overrides({"data": {"size": 8}}, ["data.format=folder"])["data"] == {"format": "folder"}


# --------------------------------------------------------------------------- renamed keys


@pytest.mark.parametrize(
    "raw, needle",
    [
        ({"data": {"light": "point"}}, "data.light was renamed data.light_type"),
        (
            {"data": {"format": "synthetic", "light": "sphere", "light_radius": 0.5}},
            "data.light was renamed data.light_type",
        ),
        ({"fit": {"method": "baseline"}}, "fit.method was renamed fit.refine"),
        ({"fit": {"method": "lm"}}, "method lm is refine: true"),
    ],
)
def test_an_old_key_names_its_new_spelling(raw, needle):
    assert needle in _error(raw)


def test_renamed_keys_work_under_their_new_spelling():
    assert set(RENAMED_KEYS) == {"data.light", "fit.method"}
    cfg = config_from_dict({"data": {"light_type": "spot"}, "fit": {"refine": False}, "model": {"light": "point"}})
    assert cfg.data.light_type == "spot" and cfg.fit.refine is False and cfg.model.light == "point"
    assert config_from_dict({}).fit.refine is True
    assert "fit.method was renamed fit.refine" in _error(apply_overrides({}, ["fit.method=baseline"]))
    for path in sorted(CONFIGS.glob("fit/*.yaml")):  # the shipped configs use the new spellings
        text = path.read_text()
        assert "method:" not in text, path


# --------------------------------------------------------------------------- no JAX to parse a config


def _package_imports(module: Path) -> set[str]:
    """The sfs_jax modules a file imports (relative imports, resolved within the package)."""
    tree = ast.parse(module.read_text())
    return {node.module or "" for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.level}


def test_config_imports_nothing_of_the_jax_model():
    pkg = Path(__file__).resolve().parents[1] / "sfs_jax"
    files = sorted((pkg / "config").glob("*.py"))
    assert {f.name for f in files} == {"__init__.py", "base.py", "data.py", "sections.py"}
    inside = set().union(*(_package_imports(f) for f in files))
    assert inside <= {"base", "data", "sections", "errors", "variables"}, inside
    assert _package_imports(pkg / "variables.py") == set()
    tops = set()
    for f in files:
        tree = ast.parse(f.read_text())
        tops |= {a.name.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.Import) for a in node.names}
        tops |= {
            (node.module or "").split(".")[0]
            for node in ast.walk(tree)
            if isinstance(node, ast.ImportFrom) and not node.level
        }
    assert tops <= {"__future__", "copy", "math", "pathlib", "typing", "yaml", "pydantic"}, tops


def test_free_variable_names_are_the_energys():
    from sfs_jax import energy
    from sfs_jax.config import FREE_VARIABLES

    assert FREE_VARIABLES == energy.ALL_VARS == energy.PIXEL_FIELDS + energy.GLOBAL_VARS


def test_a_bare_yaml_on_for_a_switch_names_the_quoted_spelling():
    """YAML 1.1 reads ``gnc: on`` as true: the error says to quote it."""
    for text, word in (("loss: {gnc: on}", "on"), ("fit: {stages: [{free: [depth], gnc: off}]}", "off")):
        with pytest.raises(ConfigError, match=f'write "{word}" in quotes'):
            config_from_dict(yaml.safe_load(text))
    assert config_from_dict(yaml.safe_load('loss: {gnc: "on"}')).loss.gnc == "on"


# --------------------------------------------------------------------------- parsing errors: one line each


def _load_error(path, sets=()) -> str:
    with pytest.raises(ConfigError) as e:
        load_config(path, list(sets))
    msg = str(e.value)
    assert "\n" not in msg, msg
    return msg


DEMO = DEMO_CONFIG


def test_a_set_value_that_is_not_yaml_names_the_item_and_the_quoting():
    msg = _load_error(DEMO, ["data.size=[1"])
    assert msg.startswith("--set 'data.size=[1': the value '[1' is not valid YAML (line 1, column 3: "), msg
    assert "put it in quotes" in msg


@pytest.mark.parametrize(
    "sets, needle",
    [
        (["data.size=-3"], "--set 'data.size=-3': data.size: Input should be greater than or equal to 8 (got -3)"),
        (["fit.solvr=lm"], "--set 'fit.solvr=lm': unknown key 'fit.solvr'"),
        (["data.noise=.inf"], "--set 'data.noise=.inf': data.noise: Input should be a finite number (got inf)"),
        (["data.noise=.nan"], "--set 'data.noise=.nan': data.noise: Input should be a finite number (got nan)"),
        (["data.noise=-.inf"], "data.noise: Input should be a finite number (got -inf)"),
        (["fit.method=baseline"], "--set 'fit.method=baseline': fit.method was renamed fit.refine"),
        (["data.format=diligent"], "demo.yaml with --set 'data.format=diligent': data: data.path is required"),
    ],
)
def test_an_error_in_a_set_value_names_the_set_item_not_the_file(sets, needle):
    msg = _load_error(DEMO, sets)
    assert needle in msg, msg


def test_an_error_in_the_file_still_names_the_file(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text("data: {size: 3}\nfit: {max_steps: 4}\n")
    msg = _load_error(path, ["fit.max_steps=5"])
    assert msg.startswith(f"{path}: data.size:"), msg
    path.write_text("data: {noise: .inf}\n")
    assert _load_error(path) == f"{path}: data.noise: Input should be a finite number (got inf)"


def test_set_indexes_a_list_with_a_number():
    stages = "fit.stages=[{free: [depth]}, {free: [depth, albedo]}]"
    cfg = load_config(DEMO, [stages, "fit.stages.1.max_steps=3"])
    assert [s.max_steps for s in cfg.fit.stages] == [None, 3] and cfg.fit.stages[1].free == ["depth", "albedo"]
    raw = apply_overrides({"fit": {"stages": [{"free": ["depth"]}]}}, ["fit.stages.0={free: [albedo]}"])
    assert raw["fit"]["stages"] == [{"free": ["albedo"]}]
    assert "--set 'fit.stages.0.max_steps=-1': fit.stages.0.max_steps: Input should be greater" in _load_error(
        DEMO, [stages, "fit.stages.0.max_steps=-1"]
    )


@pytest.mark.parametrize(
    "sets, message",
    [
        (
            ["fit.stages=[{free: [depth]}]", "fit.stages.3.max_steps=3"],
            "--set 'fit.stages.3.max_steps=3': fit.stages has 1 item(s): index 3 is out of range (0..0)",
        ),
        (
            ["fit.stages=[]", "fit.stages.0=3"],
            "--set 'fit.stages.0=3': fit.stages has 0 item(s): index 0 is out of range; give the whole list instead",
        ),
        (
            ["fit.stages=[{free: [depth]}]", "fit.stages.x.max_steps=3"],
            "--set 'fit.stages.x.max_steps=3': fit.stages is a list of 1 item(s), so the key after it must be "
            "an item index 0..0, not 'x'",
        ),
        (
            ["fit.stages.0.max_steps=3"],
            "--set 'fit.stages.0.max_steps=3': fit.stages is not a list in the config, so it has no item 0; "
            "give the whole list instead (e.g. --set 'fit.stages=[...]')",
        ),
        (["fit..max_steps=3"], "--set 'fit..max_steps=3': the key 'fit..max_steps' has an empty part"),
    ],
)
def test_set_list_index_errors_are_one_line(sets, message):
    assert _load_error(DEMO, sets).startswith(message)


@pytest.mark.parametrize(
    "content, message",
    [
        (
            b"fit: [unclosed\n",
            "not valid YAML at line 2, column 1: expected ',' or ']', but got '<stream end>' "
            "(while parsing a flow sequence started at line 1, column 6)",
        ),
        (b"data:\n  size: 3\n   noise: 1\n", "not valid YAML at line 3, column 9: mapping values are not allowed here"),
        (
            b"data:\n\tsize: 3\n",
            "not valid YAML at line 2, column 1: found character '\\t' that cannot start any token",
        ),
        (b"\x89PNG\r\n\x1a\n\x00\x00", "not a text YAML file (byte 0x89 at offset 0 is not UTF-8)"),
        (b"data: {}\x00\n", "not a text YAML file (it holds NUL bytes)"),
        (b"", "the config file is empty: give at least a data section (sfs-jax fit --demo"),
        (b"# only a comment\n\n", "the config file is empty"),
        (b"- a\n- b\n", "the top level must be a mapping"),
        (b"0\n", "the top level must be a mapping"),
    ],
)
def test_a_bad_config_file_is_one_line_naming_the_file(tmp_path, content, message):
    path = tmp_path / "run.yaml"
    path.write_bytes(content)
    msg = _load_error(path)
    assert msg.startswith(f"{path}: {message}"), msg


def test_an_empty_file_is_refused_but_an_empty_dict_is_the_defaults(tmp_path):
    from sfs_jax.apps.rig import load_rig

    (tmp_path / "rig.yaml").write_text("")
    with pytest.raises(ConfigError, match="the rig file is empty: give its keys"):
        load_rig(tmp_path / "rig.yaml")
    assert config_from_dict({}) == config_from_dict(None) and isinstance(config_from_dict({}).data, SyntheticData)
