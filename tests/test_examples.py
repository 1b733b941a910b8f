"""The notebooks in examples/ run from top to bottom (on small inputs), so they
never go stale: each notebook's cell tagged ``parameters`` is replaced by the
small values below, and the notebook is executed by a Jupyter kernel."""

from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
SMALL = {
    "01_pipeline_stage_by_stage": "SIZE_PX = 160\nFOV_A = 25.0",
    "02_batch_over_a_table": "SIZE_PX = 128\nFOV_A = 20.0\nKINKS_DEG = [6.0, 12.0]\nN_WORKERS = 2",
    "03_calibrated_microscope_file": "SIZE_PX = 128\nFOV_A = 20.0",
}


def test_every_notebook_has_small_parameters():
    assert sorted(p.stem for p in EXAMPLES.glob("*.ipynb")) == sorted(SMALL)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SMALL))
def test_notebook_runs(name, tmp_path, monkeypatch):
    nb = nbformat.read(EXAMPLES / f"{name}.ipynb", as_version=4)
    [cell] = [c for c in nb.cells if "parameters" in c.metadata.get("tags", [])]
    cell.source = SMALL[name]
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    client = nbclient.NotebookClient(nb, timeout=900, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if o.output_type == "error"]
    assert not errors
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code"
                   for o in c.get("outputs", []) if o.output_type == "stream")
    if name == "01_pipeline_stage_by_stage":      # the stages really ran on the sample
        assert "atoms in 3D" in text and "θ = " in text
    if name == "03_calibrated_microscope_file":   # the file's nm became Å
        assert "pixel size 0.15625 Å" in text
