"""Config validation: unknown keys, wrong types and impossible values are one-line errors."""

import pytest

from sfs_jax.config import ConfigError, apply_overrides, config_from_dict, load_config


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
    from pathlib import Path

    from sfs_jax.rig import load_rig

    paths = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.yaml"))
    assert any(p.name == "demo.yaml" for p in paths)
    for path in paths:
        (load_rig if path.name.startswith("rig_") else load_config)(path)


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
