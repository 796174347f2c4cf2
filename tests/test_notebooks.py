"""The tutorial notebooks run from top to bottom, and are what their generator writes.

Each notebook is executed with nbclient in a fresh ``python3`` kernel of this interpreter
(checked by a cell appended here), in a temporary working directory, with a per-cell
timeout; a cell that raises fails the test. Each is small by default (about a minute on one
core, compiles included).
"""

import importlib.util
import os
import sys
import time
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

REPO = Path(__file__).resolve().parent.parent
NOTEBOOKS = REPO / "notebooks"
NAMES = ["01_quick_start.ipynb", "02_monte_carlo.ipynb", "03_gradient_tuning.ipynb"]
CELL_TIMEOUT_S = 300


def _generator():
    spec = importlib.util.spec_from_file_location("make_notebooks", NOTEBOOKS / "make_notebooks.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_notebooks_are_generated_and_stripped():
    gen = _generator()
    assert sorted(gen.NOTEBOOKS) == NAMES == sorted(p.name for p in NOTEBOOKS.glob("*.ipynb"))
    for name in NAMES:
        text = (NOTEBOOKS / name).read_text("utf-8")
        assert text == gen.render(name), f"{name} is stale: run python notebooks/make_notebooks.py"
        nb = nbformat.reads(text, as_version=4)
        nbformat.validate(nb)
        assert nb.metadata.kernelspec.name == "python3"
        code = [c for c in nb.cells if c.cell_type == "code"]
        assert code and all(c.outputs == [] and c.execution_count is None for c in code)
        assert nb.cells[0].cell_type == "markdown" and nb.cells[0].source.startswith("# ")


@pytest.mark.parametrize("name", NAMES)
def test_notebook_executes(name, tmp_path):
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    nb.cells.append(nbformat.v4.new_code_cell("import sys\nprint(sys.executable)"))
    client = NotebookClient(
        nb,
        timeout=CELL_TIMEOUT_S,
        kernel_name="python3",
        resources={"metadata": {"path": str(tmp_path)}},
    )
    t0 = time.perf_counter()
    client.execute()  # raises CellExecutionError on the first failing cell
    print(f"{name}: {time.perf_counter() - t0:.1f} s")
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert not [o for o in cell.outputs if o.output_type == "error"]
    last = "".join(o.get("text", "") for o in nb.cells[-1].outputs).strip()
    assert os.path.realpath(last) == os.path.realpath(sys.executable)
