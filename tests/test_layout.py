"""The package's layout rules, read from its source: modules of at most 600 lines, no import
cycles (function-level imports included), no private name imported across modules, imports at
the top of modules but for the few with a stated reason, no citation of a file outside the
repository, and a README that is a front page."""

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "sfs_jax"
MODULES = sorted(PKG.rglob("*.py"))
#: imports that stay inside functions, each for a measured reason (see the comment at each)
LAZY = {
    ("sfs_jax.apps.cli", "sfs_jax.apps"),  # the command bodies load JAX: --help answers without
    ("sfs_jax.__main__", "sfs_jax.apps.cli"),  # after the signal handlers: Ctrl-C answered in the imports
    ("sfs_jax.outputs.images", "matplotlib"),  # only the PNG writers need it
    ("sfs_jax.outputs.images", "OpenEXR"),  # optional extra [exr]: depth.exr where it is installed
    ("sfs_jax.outputs.report", "resource"),  # Unix only (peak memory in the report)
    ("sfs_jax.apps.rig.report", "matplotlib"),  # only the chart needs it
    ("sfs_jax.io.formats", "OpenEXR"),  # optional extra [exr]: only an EXR file needs it
    ("sfs_jax.io.formats", "rawpy"),  # optional extra [raw]: only a RAW/DNG file needs it
}


def _name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path):
    """(target module, imported names, at the top?) of each import of a package file."""
    tree = ast.parse(path.read_text())
    name = _name(path)
    pkg = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            yield target, [a.name for a in node.names], node in tree.body
        elif isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, [], node in tree.body


def _module_graph() -> dict:
    names = {_name(p) for p in MODULES}
    graph = {}
    for p in MODULES:
        edges = set()
        for target, imported, _ in _imports(p):
            for full in [f"{target}.{n}" for n in imported] + [target]:
                if full in names and full != _name(p):
                    edges.add(full)
                    break
        graph[_name(p)] = edges
    return graph


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_module_is_over_600_lines(path):
    assert len(path.read_text().splitlines()) <= 600


def test_no_import_cycle_between_package_modules():
    graph = _module_graph()
    state = {}

    def visit(node, stack):
        state[node] = "open"
        for nxt in graph[node]:
            if state.get(nxt) == "open":
                pytest.fail("import cycle: " + " -> ".join(stack[stack.index(nxt) :] + [nxt]))
            if nxt not in state:
                visit(nxt, stack + [nxt])
        state[node] = "done"

    for node in graph:
        if node not in state:
            visit(node, [node])


def test_no_private_name_is_imported_across_modules():
    bad = [
        (_name(p), target, n)
        for p in MODULES
        for target, imported, _ in _imports(p)
        if target.startswith("sfs_jax")
        for n in imported
        if n.startswith("_") and not n.startswith("__")
    ]
    assert not bad, bad


def test_imports_are_at_the_top_but_for_the_stated_lazy_ones():
    inner = {
        (_name(p), target.split(".")[0] if not target.startswith("sfs_jax") else target)
        for p in MODULES
        for target, _, top in _imports(p)
        if not top
    }
    inner = {(m, t if t.startswith("sfs_jax") else t.split(".")[0]) for m, t in inner}
    assert inner <= LAZY, sorted(inner - LAZY)


def test_no_package_file_cites_a_file_outside_the_repository():
    cites = re.compile(r"DESIGN\.md|STYLE\.md|research-notes|\.\./shared/(?!data)")
    bad = [str(p.relative_to(ROOT)) for p in MODULES if cites.search(p.read_text())]
    assert not bad, bad


def test_the_readme_is_a_front_page():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 400
    assert "pip install -e ." in text.split("\n## ")[0] and 'pip install -e ".[test]"' in text.split("\n## ")[0]
