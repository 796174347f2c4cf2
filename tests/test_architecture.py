"""The layout of docs/architecture.md holds: imports only go downward, files stay small, the
code cites the repository's own documents.

Every ``import`` and ``from ... import`` statement in ``rvdjax/`` (module level or inside a
function) is read with ``ast`` and resolved to the layer it names; a module may import its
own layer or a lower one, never a higher one and never the package root.
"""

import ast
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
PACKAGE = REPO / "rvdjax"

#: Layer -> rank (docs/architecture.md): a layer may import the layers of lower rank only.
RANK = {
    "_errors": 0,
    "_version": 0,
    "_signals": 0,
    "io": 1,
    "soa": 1,
    "core": 2,
    "plots": 2,
    "control": 3,
    "config": 3,
    "nav": 3,
    "sim": 4,
    "studies": 5,
    "bench": 6,
    "cli": 7,
}
#: The package root and ``python -m rvdjax``: above every layer.
TOP = {"__init__", "__main__"}
MAX_LINES = 700


def _layer(module: str) -> str:
    """``rvdjax.core.lie`` -> ``core``; ``rvdjax`` -> ``""`` (the root)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _imports(path: Path) -> list[tuple[int, str]]:
    """``(line, module)`` of every rvdjax import of a file (``from rvdjax import x`` -> the
    submodule ``rvdjax.x`` where it is one, else the root)."""
    tree = ast.parse(path.read_text("utf-8"), filename=str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names if a.name.split(".")[0] == "rvdjax"]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module == "rvdjax":
                for a in node.names:
                    sub = PACKAGE / a.name
                    is_module = sub.is_dir() or sub.with_suffix(".py").is_file()
                    out.append((node.lineno, f"rvdjax.{a.name}" if is_module else "rvdjax"))
            elif node.module.split(".")[0] == "rvdjax":
                out.append((node.lineno, node.module))
        elif isinstance(node, ast.ImportFrom) and node.level > 0:
            out.append((node.lineno, "<relative>"))
    return out


def _modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE)
        yield path, rel, (rel.stem if len(rel.parts) == 1 else rel.parts[0])


def test_every_layer_is_ranked_and_documented():
    layers = {layer for _, _, layer in _modules()} - TOP
    assert layers == set(RANK), "a top-level module or package of rvdjax without a rank"
    doc = (REPO / "docs" / "architecture.md").read_text("utf-8")
    for layer in RANK:
        assert f"`{layer}`" in doc, f"docs/architecture.md does not describe the layer {layer}"


def test_imports_only_go_downward():
    bad = []
    for path, rel, layer in _modules():
        if layer in TOP:
            continue
        for line, module in _imports(path):
            where = f"rvdjax/{rel}:{line}"
            if module == "<relative>":
                bad.append(f"{where}: relative import (write the absolute module)")
                continue
            target = _layer(module)
            if target == "":
                bad.append(f"{where}: imports the package root ({module})")
            elif target != layer and RANK[target] >= RANK[layer]:
                bad.append(f"{where}: layer {layer} ({RANK[layer]}) imports {module} ({target}, "
                           f"{RANK[target]})")  # fmt: skip
    assert not bad, "\n".join(bad)


def test_the_check_catches_an_upward_import(tmp_path):
    """The walker sees imports anywhere in a file, in both forms."""
    src = tmp_path / "m.py"
    src.write_text("def f():\n    from rvdjax.cli import main\n    import rvdjax.studies.tune\n")
    assert [m for _, m in _imports(src)] == ["rvdjax.cli", "rvdjax.studies.tune"]
    src.write_text("from rvdjax import io, Scenario\n")
    assert [m for _, m in _imports(src)] == ["rvdjax.io", "rvdjax"]


@pytest.mark.parametrize("path", sorted(PACKAGE.rglob("*.py")), ids=lambda p: p.name)
def test_files_are_small_and_cite_only_the_repository(path):
    text = path.read_text("utf-8")
    n = text.count("\n")
    assert n <= MAX_LINES, f"{path.relative_to(REPO)}: {n} lines > {MAX_LINES}"
    assert not re.search(r"\bNOTES\b", text), f"{path.relative_to(REPO)} cites NOTES"
