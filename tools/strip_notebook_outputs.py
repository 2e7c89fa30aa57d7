"""Clear the outputs and execution counts of notebooks in place (the committed form).

    .venv/bin/python tools/strip_notebook_outputs.py notebooks/*.ipynb
"""

import sys

import nbformat

for path in sys.argv[1:]:
    nb = nbformat.read(path, as_version=4)
    for cell in nb.cells:
        if cell.cell_type == "code":
            cell.outputs, cell.execution_count = [], None
    nbformat.write(nb, path)
