"""Execute the notebooks end to end on tiny sizes (GOFLOCK_QUICK=1)."""

from pathlib import Path

import nbclient
import nbformat

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"


def execute(name: str, tmp_path: Path, monkeypatch, timeout: int) -> str:
    """Run notebooks/<name> in tmp_path; return its printed text (fails on any error cell)."""
    monkeypatch.setenv("GOFLOCK_QUICK", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    client = nbclient.NotebookClient(
        nb, timeout=timeout, kernel_name="python3",
        resources={"metadata": {"path": str(tmp_path)}},
    )  # fmt: skip
    client.execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    return "".join(o.get("text", "") for o in outputs if o.get("output_type") == "stream")


def test_quickstart_runs(monkeypatch, tmp_path):
    text = execute("quickstart.ipynb", tmp_path, monkeypatch, timeout=300)
    assert "goflock" in text and "baseline" in text


def test_tuning_notebook_runs(monkeypatch, tmp_path):
    text = execute("tuning.ipynb", tmp_path, monkeypatch, timeout=600)
    for expected in ("grad:", "cmaes:", "held-out objective", "paper", "95% CI"):
        assert expected in text, text
    assert (tmp_path / "tuning_loss_curves.png").stat().st_size > 5_000
