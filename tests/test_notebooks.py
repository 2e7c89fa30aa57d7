"""The analysis notebooks (notebooks/*.ipynb) run top to bottom without an error.

Each notebook is executed with nbclient in a fresh ipykernel of this interpreter (kernel name
``python3`` resolves to the kernelspec of the environment that has ipykernel, i.e. this one; the
first test checks that), with the working directory notebooks/ and TRAVLAB_NOTEBOOK_FAST=1
(small fresh measurements) unless the environment sets it. Set TRAVLAB_NOTEBOOK_OUT=DIR to keep
the executed notebooks (with outputs) there; the committed ones carry no outputs.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NB_DIR = Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(NB_DIR.glob("*.ipynb"))
KERNEL = "python3"
CELL_TIMEOUT_S = 600


@pytest.fixture
def notebook_env(monkeypatch):
    """The kernel inherits os.environ at start: fast mode, and the benchmark scenes beside the
    repository on $TRAVLAB_SCENES (the notebooks add them too, as ./travlab does)."""
    monkeypatch.setenv("TRAVLAB_NOTEBOOK_FAST", os.environ.get("TRAVLAB_NOTEBOOK_FAST", "1"))
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")


def _execute(nb, name: str):
    client = NotebookClient(nb, kernel_name=KERNEL, timeout=CELL_TIMEOUT_S, allow_errors=False,
                            resources={"metadata": {"path": str(NB_DIR)}})
    client.execute()          # raises CellExecutionError (cell source and traceback) on any error
    out = os.environ.get("TRAVLAB_NOTEBOOK_OUT")
    if out:
        Path(out).mkdir(parents=True, exist_ok=True)
        nbformat.write(nb, Path(out) / name)
    return nb


def test_notebooks_exist():
    names = {p.name for p in NOTEBOOKS}
    assert {"table1_today.ipynb", "table2_today.ipynb", "traversal_cost.ipynb", "scaling.ipynb",
            "layouts.ipynb"} <= names


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_committed_without_outputs(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    dirty = [i for i, c in enumerate(nb.cells)
             if c.cell_type == "code" and (c.get("outputs") or c.get("execution_count") is not None)]
    assert not dirty, f"{path.name}: cells {dirty} carry outputs; strip them before committing"


@pytest.mark.slow
def test_kernel_is_this_interpreter(notebook_env):
    """kernel_name='python3' must start this environment's Python (the venv's), not another one."""
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(
        "import sys; print(sys.prefix); print(sys.executable)")])
    _execute(nb, "_kernel_check.ipynb")
    prefix, executable = nb.cells[0].outputs[0]["text"].split()
    assert Path(prefix) == Path(sys.prefix), (prefix, sys.prefix)   # same environment (a venv's prefix)
    assert Path(executable).resolve() == Path(sys.executable).resolve(), (executable, sys.executable)


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs(path, notebook_env):
    nb = nbformat.read(path, as_version=4)
    _execute(nb, path.name)
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors
