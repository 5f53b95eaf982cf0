"""Write the key reference of ``docs/configuration.md`` from the pydantic schema in
``sfs_jax/config/`` (``Config`` and every section model it reaches).

    python docs/gen_configuration.py           # rewrite the reference in docs/configuration.md
    python docs/gen_configuration.py --check   # exit 1 when the file is stale, write nothing

The reference lies between ``<!-- config:start -->`` and ``<!-- config:end -->``; everything
outside the markers (hand-written prose) is kept byte for byte.  When the markers are missing the
reference is appended at the end (a missing file is created).

The schema is walked generically: ``model_fields`` of each model, recursively into fields whose
type is a model, an optional model, a list (or tuple, or mapping) of models, or a union of
models (a discriminated union names its tag).  For every key: its dotted path, its type
(``Literal`` values listed, unions joined with "or"), its constraints (``gt``, ``ge``, ``lt``,
``le``, lengths, patterns, finiteness, also inside ``Annotated`` items), its default, and its
description.  A description is the field's ``description`` (``Field(description=...)``) or, where
there is none, the ``#:`` comment lines just above the field in the class source (else a plain
``#`` comment block of more than one line there); a one-line plain comment such as
``# synthetic`` is a group label for the fields below it.  A model's docstring heads its table.
"""

from __future__ import annotations

import argparse
import ast
import collections.abc as cabc
import inspect
import io
import re
import sys
import textwrap
import tokenize
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Literal, Union, get_args, get_origin

import yaml
from pydantic import BaseModel
from pydantic.fields import FieldInfo

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

DOC = HERE / "configuration.md"
START, END = "<!-- config:start -->", "<!-- config:end -->"

_CONSTRAINTS = (
    ("gt", ">"),
    ("ge", "≥"),
    ("lt", "<"),
    ("le", "≤"),
    ("multiple_of", "multiple of"),
    ("min_length", "length ≥"),
    ("max_length", "length ≤"),
    ("pattern", "matches"),
)


# --------------------------------------------------------------------------- text helpers


def _rst_to_md(text: str) -> str:
    """``x`` and :role:`x` (reST) as `x` (Markdown)."""
    text = re.sub(r":[a-z]+:`~?([^`]+)`", r"`\1`", text)
    return text.replace("``", "`")


def _cell(text: str) -> str:
    """One table cell: one line, pipes escaped."""
    return " ".join(_rst_to_md(text).split()).replace("|", "\\|")


def _yaml(value: Any) -> str:
    """A value as it is written in a YAML config (flow style)."""
    if isinstance(value, BaseModel):
        value = value.model_dump(mode="json")
    if isinstance(value, tuple):
        value = list(value)
    try:
        out = yaml.safe_dump(value, default_flow_style=True, allow_unicode=True, width=10**6).strip()
    except yaml.YAMLError:
        return repr(value)
    return out[:-4].strip() if out.endswith("\n...") else out.removesuffix("...").strip()


def _anchor(path: str) -> str:
    return "cfg-" + (re.sub(r"[^a-z0-9]+", "-", path.lower()).strip("-") or "top")


# --------------------------------------------------------------------------- comments in the source


def _class_comments(cls: type) -> dict[str, tuple[str | None, str]]:
    """{field: (group label, comment)} from ``cls``'s own source ({} where it has none)."""
    try:
        src = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    lines = src.splitlines()
    comments: dict[int, str] = {}  # line number (1-based) -> comment text of a comment-only line
    try:
        for tok in tokenize.generate_tokens(io.StringIO(src).readline):
            if tok.type == tokenize.COMMENT and not lines[tok.start[0] - 1][: tok.start[1]].strip():
                comments[tok.start[0]] = tok.string
    except (tokenize.TokenError, IndentationError):
        return {}
    tree = ast.parse(src)
    body = next((n for n in tree.body if isinstance(n, ast.ClassDef)), None)
    if body is None:
        return {}
    out: dict[str, tuple[str | None, str]] = {}
    group = None
    for node in body.body:
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        block, i = [], node.lineno - 1
        while i in comments:
            block.insert(0, comments[i])
            i -= 1
        doc = [c[2:].strip() for c in block if c.startswith("#:")]
        plain = [c[1:].strip() for c in block if not c.startswith("#:")]
        text = " ".join(doc)
        if plain and not doc and len(plain) == 1 and len(plain[0]) <= 40 and not plain[0].endswith("."):
            group = plain[0]
        elif plain and not doc:
            text = " ".join(plain)
        out[node.target.id] = (group, text)
    return out


def _comments(model: type[BaseModel]) -> dict[str, tuple[str | None, str]]:
    """:func:`_class_comments` over the model's bases too (a field's own class wins)."""
    out: dict[str, tuple[str | None, str]] = {}
    for cls in reversed(model.__mro__):
        if isinstance(cls, type) and issubclass(cls, BaseModel) and cls is not BaseModel:
            out.update(_class_comments(cls))
    return out


# --------------------------------------------------------------------------- types


def _is_model(t: Any) -> bool:
    return isinstance(t, type) and issubclass(t, BaseModel)


def _constraints(metadata) -> list[str]:
    out = []
    for m in metadata or ():
        if isinstance(m, FieldInfo):  # Field(...) inside Annotated[...]
            out += _constraints(m.metadata)
            continue
        for attr, sym in _CONSTRAINTS:
            v = getattr(m, attr, None)
            if v is not None:
                out.append(f"{sym} `{v}`" if attr == "pattern" else f"{sym} {_yaml(v)}")
        if getattr(m, "allow_inf_nan", None) is False:
            out.append("finite")
        if getattr(m, "strict", None) is True:
            out.append("strict")
    return out


_SEQ = (list, set, frozenset, typing.Sequence, cabc.Sequence)
_MAP = (dict, typing.Mapping, cabc.Mapping)


def _is_union(origin) -> bool:
    return origin is Union or origin is types.UnionType


def _type_str(t: Any, links: dict[type, str]) -> str:
    if t is type(None) or t is None:
        return "null"
    if t is Any:
        return "any"
    origin, args = get_origin(t), get_args(t)
    if origin is Annotated:
        extra = _constraints(args[1:])
        base = _type_str(args[0], links)
        return f"{base} ({', '.join(extra)})" if extra else base
    if origin is Literal:
        vals = [f"`{_yaml(v)}`" for v in args]
        return vals[0] if len(vals) == 1 else "one of " + ", ".join(vals)
    if _is_union(origin):
        parts = [_type_str(a, links) for a in args if a is not type(None)]
        if type(None) in args:
            parts.append("null")
        return " or ".join(parts)
    if origin in _SEQ:
        return "list of " + (_type_str(args[0], links) if args else "any")
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return "list of " + _type_str(args[0], links)
        return "list (" + ", ".join(_type_str(a, links) for a in args) + ")"
    if origin in _MAP:
        k, v = (args + (Any, Any))[:2]
        return f"mapping of {_type_str(k, links)} to {_type_str(v, links)}"
    if _is_model(t):
        return f"[{t.__name__}](#{links[t]})" if t in links else t.__name__
    if isinstance(t, type):
        return {int: "integer", float: "number", str: "string", bool: "boolean", Path: "path"}.get(t, t.__name__)
    return str(t).replace("typing.", "")


def _models_in(t: Any, tag: str | None = None) -> list[tuple[type[BaseModel], str, str | None]]:
    """The models a field's type holds, each with the suffix of its key path ("" the value is the
    model, "[]" items of a list, "{}" values of a mapping) and its union tag (``Tag``), if any."""
    if _is_model(t):
        return [(t, "", tag)]
    origin, args = get_origin(t), get_args(t)
    if origin is Annotated:
        tags = [m.tag for m in args[1:] if type(m).__name__ == "Tag" and isinstance(getattr(m, "tag", None), str)]
        return _models_in(args[0], tags[0] if tags else tag)
    if _is_union(origin):
        return [m for a in args for m in _models_in(a)]
    if origin in _SEQ + (tuple,):
        return [(m, "[]" + s, g) for a in args if a is not Ellipsis for m, s, g in _models_in(a)]
    if origin in _MAP and len(args) == 2:
        return [(m, "{}" + s, g) for m, s, g in _models_in(args[1])]
    return []


def _literal_values(model: type[BaseModel], key: str) -> tuple:
    f = model.model_fields.get(key)
    if f is None:
        return ()
    t = f.annotation
    while get_origin(t) is Annotated:
        t = get_args(t)[0]
    return get_args(t) if get_origin(t) is Literal else ()


def _discriminator(field, held) -> str | None:
    """The key that chooses among a union's models: the field's discriminator when it names one;
    for a callable discriminator (``Discriminator(fn)``), the one ``Literal`` key every model
    has whose values hold that model's tag (None when no key does)."""
    d = field.discriminator
    for m in field.metadata or ():
        if d is None and type(m).__name__ == "Discriminator":
            d = m
    if d is None:
        return None
    inner = getattr(d, "discriminator", d)
    if isinstance(inner, str):
        return inner
    models = [(m, g) for m, _, g in held]
    if not models:
        return None
    common = set.intersection(*(set(m.model_fields) for m, _ in models))
    for key in sorted(common, key=list(models[0][0].model_fields).index):
        if all(g is not None and g in _literal_values(m, key) for m, g in models):
            return key
    return None


def _tag(model: type[BaseModel], key: str | None, tag: str | None) -> str | None:
    if tag is not None:
        return f"`{_yaml(tag)}`"
    vals = _literal_values(model, key) if key else ()
    return ", ".join(f"`{_yaml(v)}`" for v in vals) or None


# --------------------------------------------------------------------------- the reference


def _sections(root: type[BaseModel]) -> list[tuple[str, type[BaseModel], str | None]]:
    """(key path, model, note) for every model reached from ``root``, depth first, in field order."""
    out: list[tuple[str, type[BaseModel], str | None]] = []

    def walk(model, path, note, stack):
        out.append((path, model, note))
        for name, f in model.model_fields.items():
            key = f.alias or name
            held = _models_in(f.annotation)
            disc = _discriminator(f, held)
            for sub, suffix, tag in held:
                if sub in stack:
                    continue
                sub_path = f"{path}.{key}{suffix}" if path else f"{key}{suffix}"
                shown = _tag(sub, disc, tag) if (disc or tag) else None
                if shown and disc:
                    sub_note = f"with `{sub_path}.{disc}`: {shown}"
                elif shown:
                    sub_note = f"union member {shown}"
                else:
                    sub_note = f"one of {len(held)} schemas" if len(held) > 1 else None
                walk(sub, sub_path, sub_note, stack | {sub})

    walk(root, "", None, {root})
    return out


def _default(f) -> str:
    if f.is_required():
        return "required"
    try:
        v = f.get_default(call_default_factory=True)
    except Exception as e:  # a default factory that needs validated data
        return f"(computed: {type(e).__name__})"
    if _is_model(type(v)):
        return "its defaults" if len(_models_in(f.annotation)) <= 1 else f"{type(v).__name__}, its defaults"
    return f"`{_yaml(v)}`"


def _doc(model: type[BaseModel]) -> str:
    doc = model.__doc__
    if not doc or doc == BaseModel.__doc__ or any(doc == b.__doc__ for b in model.__mro__[1:]):
        return ""
    return " ".join(_rst_to_md(inspect.cleandoc(doc)).split())


def reference(root: type[BaseModel] | None = None) -> str:
    """The Markdown between the markers (markers included)."""
    if root is None:
        from sfs_jax.config import Config as root
    sections = _sections(root)
    anchors: list[str] = []
    for path, model, _ in sections:
        anchor = _anchor(path)
        if anchor in anchors:
            anchor = _anchor(f"{path} {model.__name__}")
        anchors.append(anchor)
    where = {(path, model): anchor for (path, model, _), anchor in zip(sections, anchors)}
    lines = [
        START,
        "",
        "<!-- generated by `python docs/gen_configuration.py` from sfs_jax/config/; "
        "edit the schema or the prose outside these markers, not this block -->",
        "",
    ]
    for (path, model, note), anchor in zip(sections, anchors):
        title = f"`{path}`" if path else "Top level"
        title += f" {note}" if note else ""
        lines += [f'<a id="{anchor}"></a>', "", f"### {title} ({model.__name__})", ""]
        if _doc(model):
            lines += [_doc(model), ""]
        comments = _comments(model)
        rows, group = [], None
        for name, f in model.model_fields.items():
            key = f.alias or name
            g, comment = comments.get(name, (None, ""))
            if g and g != group:
                rows.append(f"| *{_cell(g)}:* | | | |")
                group = g
            full = f"{path}.{key}" if path else key
            held = _models_in(f.annotation)
            links = {m: where[(full + suffix, m)] for m, suffix, _ in held if (full + suffix, m) in where}
            typ = _type_str(f.annotation, links)
            cons = _constraints(f.metadata)
            disc = _discriminator(f, held)
            if disc:
                cons.append(f"chosen by `{disc}`")
            if cons:
                typ += " (" + ", ".join(cons) + ")"
            desc = f.description or comment or ""
            rows.append(f"| `{full}` | {_cell(typ)} | {_cell(_default(f))} | {_cell(desc)} |")
        if rows:
            lines += ["| key | type | default | description |", "| --- | --- | --- | --- |", *rows, ""]
        else:
            lines += ["(no keys)", ""]
    lines.append(END)
    return "\n".join(lines)


def rewrite(old: str, text: str) -> str:
    """``old`` with its reference replaced by ``text`` (appended when the markers are missing)."""
    if START in old and END in old and old.index(START) < old.index(END):
        a, b = old.index(START), old.index(END) + len(END)
        return old[:a] + text + old[b:]
    if not old:
        return "# Configuration\n\n" + text + "\n"
    return old.rstrip("\n") + "\n\n" + text + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--doc", type=Path, default=DOC)
    ap.add_argument("--check", action="store_true", help="exit 1 when the file is stale; write nothing")
    args = ap.parse_args(argv)
    old = args.doc.read_text() if args.doc.is_file() else ""
    new = rewrite(old, reference())
    if args.check:
        if new != old:
            print(f"{args.doc} is stale: run python docs/gen_configuration.py")
            return 1
        print(f"{args.doc} is up to date")
        return 0
    args.doc.write_text(new)
    print(f"wrote the configuration reference of {args.doc}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
