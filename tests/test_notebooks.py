"""The notebooks run top to bottom (reduced sizes: SLICEJAX_NOTEBOOK_QUICK=1, read by each
notebook's parameter cell) and fail the test if a cell raises."""

import time
from pathlib import Path

import nbclient  # test extras: a missing package fails the suite, it does not skip it
import nbformat
import pytest

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
# At reduced sizes each notebook takes half a minute to a minute on this 2-core machine
# (kernel start, several compilations each), about two minutes for all four: they belong to
# the default suite, so `make test` (and CI) executes every notebook.


def _params():
    return [pytest.param(p, id=p.stem) for p in sorted(NOTEBOOKS.glob("*.ipynb"))]


@pytest.mark.parametrize("path", _params())
def test_notebook_runs(path, tmp_path, monkeypatch):
    monkeypatch.setenv("SLICEJAX_NOTEBOOK_QUICK", "1")
    # the kernel inherits the environment: keep its caches and outputs out of the user's
    monkeypatch.setenv("SLICEJAX_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("SLICEJAX_NOTEBOOK_OUT", str(tmp_path / "out"))
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(NOTEBOOKS)}})
    t0 = time.perf_counter()
    client.execute()  # raises CellExecutionError naming the cell if one raises
    print(f"{path.name}: {time.perf_counter() - t0:.1f} s")
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if o.get("output_type") == "error"]
    assert not errors
