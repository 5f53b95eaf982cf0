"""The docs: docs/configuration.md's key reference is current (regenerated in memory from
sfs_jax/config/ and compared), the generator walks any pydantic schema, and every relative
link in README.md and docs/*.md points at a file that exists."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path
from typing import Annotated, Literal, Union

from pydantic import BaseModel, ConfigDict, Discriminator, Field, Tag

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def _generator():
    spec = importlib.util.spec_from_file_location("gen_configuration", DOCS / "gen_configuration.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_configuration_md_is_current():
    gen = _generator()
    text = (DOCS / "configuration.md").read_text()
    assert gen.START in text and gen.END in text, "docs/configuration.md lost its generated-reference markers"
    assert gen.rewrite(text, gen.reference()) == text, (
        "docs/configuration.md is stale against sfs_jax/config/: run python docs/gen_configuration.py"
    )


def test_configuration_md_names_every_key():
    from sfs_jax.config import Config

    gen = _generator()
    text = (DOCS / "configuration.md").read_text()
    for path, model, _ in gen._sections(Config):
        for name in model.model_fields:
            key = f"{path}.{name}" if path else name
            assert f"| `{key}` |" in text, key


# a toy schema with every construct the generator walks
class _S(BaseModel):
    model_config = ConfigDict(extra="forbid")


class _Leaf(_S):
    """A leaf."""

    #: how big
    n: int = Field(3, ge=1, le=9)
    tags: list[Annotated[float, Field(gt=0)]] = []


class _A(_S):
    kind: Literal["a"] = "a"
    x: float = Field(1.0, description="the x of a")


class _B(_S):
    kind: Literal["b"] = "b"
    # plain group
    y: str | None = None


def _tag_of(v):
    return v.get("kind", "a") if isinstance(v, dict) else getattr(v, "kind", None)


class _Top(_S):
    mode: Literal["fast", "on", "off"] | None = "on"
    leaf: _Leaf = _Leaf()
    leaves: list[_Leaf] | None = None
    shape: Union[_A, _B] = Field(default_factory=_A, discriminator="kind")
    tagged: Annotated[Union[Annotated[_A, Tag("a")], Annotated[_B, Tag("b")]], Discriminator(_tag_of)] = _A()
    required: int


def test_generator_walks_literals_unions_and_lists_of_models():
    gen = _generator()
    ref = gen.reference(_Top)
    assert ref.startswith(gen.START) and ref.endswith(gen.END)
    assert "| `mode` | one of `fast`, `'on'`, `'off'` or null | `'on'` |" in ref
    assert "| `required` | integer | required |" in ref
    assert "| `leaf.n` | integer (≥ 1, ≤ 9) | `3` | how big |" in ref
    assert "| `leaf.tags` | list of number (> 0) | `[]` |" in ref
    assert "| `leaves[].n` |" in ref and "list of [_Leaf](#cfg-leaves) or null" in ref
    assert "| `shape.x` | number | `1.0` | the x of a |" in ref and "| `shape.y` |" in ref
    assert "(chosen by `kind`)" in ref and "with `shape.kind`: `a`" in ref and "with `shape.kind`: `b`" in ref
    assert "with `tagged.kind`: `a`" in ref and "| `tagged.y` |" in ref
    assert "| *plain group:* | | | |" in ref
    assert "A leaf." in ref
    # rerunnable: the prose outside the markers is kept, the block replaced
    doc = "# t\n\nprose\n\n" + ref + "\n\nmore prose\n"
    assert gen.rewrite(doc, ref) == doc
    assert gen.rewrite("# t\n", ref) == "# t\n\n" + ref + "\n"


_LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")


def _relative_links(path: Path):
    text = path.read_text()
    text = re.sub(r"```.*?```", "", text, flags=re.S)  # not in code blocks
    for target in _LINK.findall(text):
        if re.match(r"[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
            continue  # a URL, a mailto: or an anchor on the same page
        yield target.split("#", 1)[0]


def test_relative_links_resolve():
    files = [ROOT / "README.md", *sorted(DOCS.glob("*.md"))]
    broken = [
        f"{f.relative_to(ROOT)} -> {t}" for f in files for t in _relative_links(f) if t and not (f.parent / t).exists()
    ]
    assert not broken, broken
