"""Fuzzing the config loader with hypothesis: random YAML documents, random ``--set`` items and
random raw dicts give a :class:`~sfs_jax.config.Config` or a one-line ConfigError, never another
exception (a traceback at the command line).  Derandomized (the same examples every run) and
bounded, so CI's share stays small."""

from __future__ import annotations

import tempfile
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from sfs_jax.config import (
    DATA_FORMATS,
    DEMO_CONFIG,
    Config,
    ConfigError,
    DepthPriorConfig,
    StageConfig,
    config_from_dict,
    load_config,
)

DEMO = DEMO_CONFIG
FUZZ = settings(
    derandomize=True, deadline=None, max_examples=150, suppress_health_check=[HealthCheck.too_slow], database=None
)


def _keys() -> list[str]:
    """Every dotted key of the schema (data keys of every format, and those of stage 0)."""
    keys = set()
    for name, field in Config.model_fields.items():
        if name == "data":
            keys |= {f"data.{k}" for cls in DATA_FORMATS.values() for k in cls.model_fields}
            continue
        section = DepthPriorConfig if name == "depth_prior" else field.annotation
        keys |= {f"{name}.{k}" for k in section.model_fields} | {name}
    keys |= {f"fit.stages.0.{k}" for k in StageConfig.model_fields}
    return sorted(keys)


KEYS = _keys()
WORDS = ["auto", "point", "lm", "diligent", "synthetic", "folder", "depth", "albedo", "on", "off", "srgb", "null"]

scalars = (
    st.none()
    | st.booleans()
    | st.integers(-(10**20), 10**20)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=12)
    | st.sampled_from(WORDS)
)
values = st.recursive(
    scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.sampled_from(WORDS) | st.text(max_size=6), inner),
    max_leaves=12,
)
# a raw config: known sections and keys with random values, and the odd unknown key
raw_configs = st.dictionaries(
    st.sampled_from(KEYS) | st.text(max_size=8),
    values,
    max_size=6,
).map(lambda flat: _nest(flat))


def _nest(flat: dict) -> dict:
    """A nested dict of dotted keys (a numeric part makes a one-item list; a clash: the later
    key wins)."""
    raw: dict = {}
    for key, value in flat.items():
        node, parts = raw, key.split(".")
        for p, after in zip(parts[:-1], parts[1:]):
            nxt = node.get(p) if isinstance(node, dict) else node[0]
            if not isinstance(nxt, (dict, list)) or nxt == []:
                nxt = [{}] if after.isdigit() else {}
                if isinstance(node, dict):
                    node[p] = nxt
                else:
                    node[0] = nxt
            node = nxt
        if isinstance(node, dict):
            node[parts[-1]] = value
        else:
            node[0] = value
    return raw


def _one_line(err: ConfigError) -> str:
    msg = str(err)
    assert msg and "\n" not in msg and "\r" not in msg, repr(msg)
    return msg


@pytest.fixture(scope="module")
def folder():
    with tempfile.TemporaryDirectory() as d:
        yield Path(d)


def _load(path, sets=()):
    try:
        return load_config(path, list(sets))
    except ConfigError as e:
        return _one_line(e)


@FUZZ
@given(doc=st.text(max_size=80) | st.binary(max_size=40).map(lambda b: b.decode("latin-1")))
@example(doc="data: {size: [1\n")
@example(doc="\ufeffdata: {size: 16}\n")
@example(doc="a: &x [*x]\n")
@example(doc="data: !!binary aGVsbG8=\n")
@example(doc="--- {}\n--- {}\n")
def test_random_text_is_a_config_or_one_line(folder, doc):
    path = folder / "text.yaml"
    path.write_text(doc, encoding="utf-8", errors="surrogatepass")
    _load(path)


@FUZZ
@given(data=st.binary(max_size=60))
@example(data=b"\xff\xfed\x00a\x00")
@example(data=b"\xc3\x28: 1\n")
def test_random_bytes_are_a_config_or_one_line(folder, data):
    path = folder / "bytes.yaml"
    path.write_bytes(data)
    _load(path)


@FUZZ
@given(raw=raw_configs)
def test_random_documents_of_known_keys_are_a_config_or_one_line(folder, raw):
    """Documents of the schema's own keys reach the validators (not only the YAML parser)."""
    path = folder / "doc.yaml"
    path.write_text(yaml.safe_dump(raw))
    _load(path)
    try:
        config_from_dict(raw, "fuzz")
    except ConfigError as e:
        assert _one_line(e).startswith("fuzz: ")


set_items = st.tuples(
    st.sampled_from(KEYS) | st.text(max_size=10),
    st.sampled_from(["", ".", ".0", ".1", ".x"]),
    st.text(max_size=16) | values.map(lambda v: yaml.safe_dump(v, default_flow_style=True).strip()),
).map(lambda t: f"{t[0]}{t[1]}={t[2]}")


@FUZZ
@given(sets=st.lists(set_items | st.text(max_size=12), max_size=4))
@example(sets=["data.size=[1"])
@example(sets=["fit.stages=[{free: [depth]}]", "fit.stages.0.max_steps=.inf"])
@example(sets=["fit.stages=[3]", "fit.stages.0.free.0=depth"])
@example(sets=["fit=3", "fit.stages.0=1"])
@example(sets=["data.format=[1]"])
@example(sets=["=1", ".=2", "a.=3"])
def test_random_set_items_are_a_config_or_one_line(sets):
    msg = _load(DEMO, sets)
    if isinstance(msg, str) and msg.startswith("--set"):
        assert any(msg.startswith(f"--set {s!r}") for s in sets), (msg, sets)


@FUZZ
@given(raw=values)
@example(raw={"data": {"format": ["diligent"]}})
@example(raw={"data": None, "fit": []})
@example(raw={1: 2})
def test_random_raw_values_are_a_config_or_one_line(raw):
    """``config_from_dict`` of anything YAML can give (not only mappings)."""
    try:
        config_from_dict(raw if isinstance(raw, dict) else {"data": raw}, "fuzz")
    except ConfigError as e:
        _one_line(e)
