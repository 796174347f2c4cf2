"""The documentation agrees with the code: configuration reference, links, README.

* docs/configuration.md is parsed on its own (not through its generator) and compared with
  the default ``Scenario``: every key of the code is in the page with the same default,
  unit and section, and every key of the page exists in the code. The page must also be
  exactly what ``docs/gen_configuration.py`` writes today.
* Every relative link and image in README.md and docs/*.md resolves (files and anchors).
* The README keeps its quick-start commands verbatim, lists every CLI command, and its Python
  API example runs (shrunk: 5 control periods, 2 rollouts, Euler steps, so it compiles fast).
"""

import dataclasses
import importlib.util
import math
import re
import tomllib
from pathlib import Path

import jax
import numpy as np
import pytest

from rvdjax import cli, config
from rvdjax.config import Scenario

REPO = Path(__file__).resolve().parent.parent
DOCS = REPO / "docs"
README = REPO / "README.md"
QUICK_START = [
    "pip install -e . && rvdjax simulate --out out/paper",
    'pip install -e ".[dev]" && pytest -n 2 -q',
]
MAX_IMAGE_BYTES = 300 * 1024


def _load(path: Path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# ------------------------------------------------------------------------------------------
# docs/configuration.md
# ------------------------------------------------------------------------------------------


def _cells(line: str) -> list[str]:
    """The cells of a markdown table row (``\\|`` is an escaped pipe inside a cell)."""
    parts = re.split(r"(?<!\\)\|", line.strip())
    return [p.strip().replace("\\|", "|").replace("\\*", "*") for p in parts[1:-1]]


def _parse_default(text: str):
    """A default cell: TOML, or ``diag(a, b, ...)`` for a diagonal matrix."""
    m = re.fullmatch(r"diag\((.*)\)", text)
    if m:
        d = [float(x) for x in m.group(1).split(",")]
        return [[d[i] if i == j else 0.0 for j in range(len(d))] for i in range(len(d))]
    return tomllib.loads(f"v = {text}")["v"]


def _reference_rows() -> dict[tuple[str, str], dict]:
    """``(section, key) -> {unit, default, heading}`` from the page's tables."""
    rows, heading = {}, None
    for line in (DOCS / "configuration.md").read_text("utf-8").splitlines():
        h = re.fullmatch(r"## \[(\w+)\]", line.strip())
        if h:
            heading = h.group(1)
        if not line.startswith("| `"):
            continue
        cells = _cells(line)
        assert len(cells) == 5, line
        key = cells[0].strip("`")
        section, name = key.split(".", 1)
        assert (section, name) not in rows, f"{key} listed twice"
        rows[(section, name)] = {
            "unit": cells[1],
            "default": _parse_default(cells[2].strip("`")),
            "heading": heading,
            "valid": cells[3],
            "meaning": cells[4],
        }
    return rows


def _same(a, b) -> bool:
    """Equal values of the same kinds (an int default is not a float, a bool not an int)."""
    if isinstance(a, list | tuple) or isinstance(b, list | tuple):
        return (
            isinstance(a, list | tuple)
            and isinstance(b, list | tuple)
            and len(a) == len(b)
            and all(_same(x, y) for x, y in zip(a, b, strict=True))
        )
    if type(a) is not type(b):
        return False
    if isinstance(a, float) and math.isnan(a):
        return math.isnan(b)
    return a == b


def test_configuration_reference_matches_the_code():
    rows = _reference_rows()
    code = Scenario.paper().to_dict()
    code_keys = {(s, k) for s, keys in code.items() for k in keys}
    assert code_keys - rows.keys() == set(), "keys of the code missing from the page"
    assert rows.keys() - code_keys == set(), "keys of the page that the code does not have"
    sections = {f.name: f.default_factory for f in dataclasses.fields(Scenario)}
    for (section, name), row in rows.items():
        assert row["heading"] == section, f"{section}.{name} under [{row['heading']}]"
        want = code[section][name]
        assert _same(row["default"], want), (f"{section}.{name}", row["default"], want)
        info = sections[section].__dataclass_fields__[name].metadata["rvdjax"]
        assert row["unit"] == (info.unit or "-"), f"{section}.{name}"
        assert row["meaning"] and row["valid"], f"{section}.{name}"
    # the page follows the code's order (sections, then keys)
    assert list(rows) == [(s, k) for s, keys in code.items() for k in keys]


def test_configuration_reference_detects_drift():
    """The comparison above fails on a page that is out of date (here: a changed default)."""
    rows = _reference_rows()
    row = rows[("sim", "dt")]
    assert _same(row["default"], Scenario.paper().sim.dt)
    assert not _same(row["default"], Scenario.paper().sim.dt * 2)
    assert not _same(1, 1.0) and not _same(True, 1) and _same([1.0, 2.0], (1.0, 2.0))


def test_configuration_reference_is_generated():
    gen = _load(DOCS / "gen_configuration.py")
    text = (DOCS / "configuration.md").read_text("utf-8")
    assert text == gen.render(), "stale: run python docs/gen_configuration.py"
    assert gen.main(["--check"]) == 0
    # the reference covers exactly the keys TOML output writes
    toml_keys = re.findall(r"^(\w+) = ", Scenario.paper().to_toml(), flags=re.M)
    assert len(config.reference()) == len(toml_keys)


# ------------------------------------------------------------------------------------------
# links
# ------------------------------------------------------------------------------------------


def _slug(heading: str) -> str:
    """GitHub's anchor of a markdown heading."""
    s = heading.strip().lower().replace("`", "")
    s = re.sub(r"[^\w\- ]", "", s)
    return s.replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    text = path.read_text("utf-8")
    heads = re.findall(r"^#{1,6} (.+)$", text, flags=re.M)
    return {_slug(h) for h in heads} | set(re.findall(r'<a id="([^"]+)"', text))


MARKDOWN = [README, *sorted(DOCS.glob("*.md"))]


@pytest.mark.parametrize("page", MARKDOWN, ids=lambda p: p.name)
def test_relative_links_resolve(page):
    text = re.sub(r"```.*?```", "", page.read_text("utf-8"), flags=re.S)
    text = re.sub(r"`[^`\n]*`", "", text)  # code spans are not links
    links = re.findall(r"\]\(([^)\s]+)\)", text)
    bad = []
    for link in links:
        if re.match(r"[a-z]+:", link):  # http:, https:, mailto:
            continue
        target, _, anchor = link.partition("#")
        path = (page.parent / target).resolve() if target else page
        if not path.exists():
            bad.append(f"{link}: no such file")
        elif anchor and path.suffix == ".md" and anchor not in _anchors(path):
            bad.append(f"{link}: no such heading")
    assert not bad, "\n".join(bad)


def test_slug_rule():
    assert _slug("Interpretations (where the paper is silent)") == (
        "interpretations-where-the-paper-is-silent"
    )
    assert _slug("The relative state: `h` and `sigma`") == "the-relative-state-h-and-sigma"
    assert _slug("[target]") == "target"


# ------------------------------------------------------------------------------------------
# README
# ------------------------------------------------------------------------------------------


def test_readme_quick_start_sections_and_pictures():
    text = README.read_text("utf-8")
    for cmd in QUICK_START:
        assert f"```bash\n{cmd}\n```" in text, cmd
    perf = text.split("\n## Performance\n", 1)[1].split("\n## ", 1)[0]
    assert "(docs/performance.md)" in perf
    for name in cli.COMMANDS:  # the command table
        assert f"| `rvdjax {name}" in text, name
    images = re.findall(r"!\[[^\]]*\]\((docs/img/[^)]+)\)", text)
    assert len(images) >= 3
    for rel in images:
        data = (REPO / rel).read_bytes()
        assert data.startswith(b"\x89PNG\r\n\x1a\n") and 10_000 < len(data) < MAX_IMAGE_BYTES
    # the captions give the commands that docs/make_images.py runs
    gen = _load(DOCS / "make_images.py")
    for args in (gen.MONTECARLO, gen.TUNE):
        shown = " ".join(a for a in args if a != "--quiet")
        assert f"`rvdjax {shown} --out" in text, shown


def _python_example() -> str:
    text = README.read_text("utf-8")
    section = text.split("\n## Python API\n", 1)[1]
    return re.search(r"```python\n(.*?)```", section, flags=re.S).group(1)


def test_readme_python_example_runs():
    code = _python_example()
    shrink = {
        '"sim.horizon=5"': '"sim.horizon=0.05", "sim.solver=euler"',
        "jax.random.key(1), 256)": "jax.random.key(1), 2)",
    }
    for old, new in shrink.items():
        assert code.count(old) == 1, f"the README example changed: {old!r} not found once"
        code = code.replace(old, new)
    ns: dict = {}
    exec(compile(code, "README.md", "exec"), ns)
    assert ns["traj"].rel_position.shape == (5, 3)
    assert ns["batch"].rel_position.shape == (2, 5, 3)
    leaves = [np.asarray(x) for x in jax.tree.leaves(ns["grads"])]
    assert len(leaves) == 6 and all(np.all(np.isfinite(x)) for x in leaves)
    assert any(np.any(x != 0) for x in leaves)
