"""The notebooks run top to bottom without error (executed with nbclient)."""
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NB = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


@pytest.mark.parametrize("path", NB, ids=[p.name for p in NB])
def test_notebook_executes(path, tmp_path, monkeypatch):
    monkeypatch.setenv("SILOJAX_RESULTS", str(tmp_path))  # io.results_dir: not the project's results/
    nb = nbformat.read(path, as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if "image/png" in o.get("data", {})]
    assert len(images) >= 2  # the collision and the incline figures
