"""notebooks/iou_dashboard.ipynb executes end to end on a runs folder and an Optuna study given by environment."""

from __future__ import annotations

from pathlib import Path

import pytest

from bev360.record import SCHEMA_VERSION
from helpers import report_fixtures as fx

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "iou_dashboard.ipynb"


def _outputs(nb) -> tuple[str, str, list[dict]]:
    """All text (streams and text/plain), all rich HTML/SVG output, and the error outputs of a notebook."""
    text, rich, errors = [], [], []
    for cell in nb.cells:
        for out in cell.get("outputs", []):
            if out["output_type"] == "error":
                errors.append(out)
            elif out["output_type"] == "stream":
                text.append(out["text"])
            else:
                data = out.get("data", {})
                text.append(data.get("text/plain", ""))
                rich.append(data.get("text/html", "") + data.get("image/svg+xml", ""))
    return "".join(text), "".join(rich), errors


def test_dashboard_notebook_executes(tmp_path, monkeypatch):
    nbformat = pytest.importorskip("nbformat", reason="pip install nbformat nbclient ipykernel (dev extras)")
    nbclient = pytest.importorskip("nbclient", reason="pip install nbformat nbclient ipykernel (dev extras)")
    fake = fx.write_runs(tmp_path / "logs", pictures=0)
    url = fx.write_study(tmp_path / "gamma.db", gammas=(0.25, 3.0))
    monkeypatch.setenv("BEV360_RUNS_DIR", str(tmp_path / "logs"))
    monkeypatch.setenv("BEV360_STORAGE", url)
    monkeypatch.setenv("BEV360_STUDY", "gamma")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), "commit the notebook cleared"
    client = nbclient.NotebookClient(
        nb, timeout=180, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()
    text, rich, errors = _outputs(nb)
    assert not errors, "\n".join(e["ename"] + ": " + e["evalue"] for e in errors)
    assert f"{len(fake.valid)} runs" in text and "2 complete Optuna trials" in text
    # write_runs leaves one record from before schema versions; it reads as v0 beside the current ones.
    assert f"run records by schema version: v0: 1, v{SCHEMA_VERSION}: {len(fake.valid) - 1}" in text
    assert "'FAIL': 2" in text  # the study summary counts failed trials
    for bad in fake.bad:
        assert str(bad) in text
    # The γ table, printed: a header line, then one row per γ of the runs and the trials, in order.
    lines = text[text.index("IoU (%) per range against focal-loss γ") :].splitlines()
    assert "coarse_fine · efficientnet_b4 IoU_100" in lines[1] and "dense · resnet101 IoU_20" in lines[1]
    gammas = sorted(set(fx.GAMMAS) | {0.25, 3.0})
    assert [line.split()[0] for line in lines[2 : 2 + len(gammas)]] == [f"{g:g}" for g in gammas]
    # …and as HTML, with the three plots and the efficiency scatter.
    assert rich.count("<tr data-gamma=") == len(gammas)
    for name in ("gamma-iou_100", "gamma-iou_50", "gamma-iou_20", "efficiency"):
        assert f'data-plot="{name}"' in rich
    assert "eff. score" in text
