"""The quick-start notebook runs top to bottom at a small size, and its two paired files
(notebooks/quickstart.ipynb and the jupytext percent script quickstart.py) hold the same cells."""

from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
jupytext = pytest.importorskip("jupytext")

NB = Path(__file__).resolve().parents[1] / "notebooks" / "quickstart.ipynb"


def test_ipynb_and_py_are_in_sync():
    a = nbformat.read(NB, as_version=4)
    b = jupytext.read(NB.with_suffix(".py"))
    cells = [(c.cell_type, c.source.strip()) for c in a.cells]
    assert cells == [(c.cell_type, c.source.strip()) for c in b.cells], (
        "notebooks/quickstart.ipynb and quickstart.py differ: run "
        "`jupytext --sync notebooks/quickstart.py`"
    )
    assert all(not c.get("outputs") for c in a.cells if c.cell_type == "code")


def test_notebook_executes_at_a_small_size(tmp_path, monkeypatch):
    monkeypatch.setenv("JAXCRACK_NOTEBOOK_N", "6")
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    monkeypatch.delenv("MPLBACKEND", raising=False)  # the kernel's inline backend shows figures
    nb = nbformat.read(NB, as_version=4)
    client = nbclient.NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.output_type == "error"]
    text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
    assert "6 x 6 vertices, 60 cells" in text
    assert "crack-like" in text and "IP-like" in text and "analytic p_c" in text
    assert "IP-like run: step below" in text  # the calibration converged
    shown = ("display_data", "execute_result")  # pyplot figures, and a Figure as a cell's value
    images = [o for o in outputs if o.output_type in shown and "image/png" in o.data]
    assert len(images) == 4  # snapshots, drying curves, Delta X, calibration
