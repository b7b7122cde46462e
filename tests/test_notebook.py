"""notebooks/iou_dashboard.ipynb executes end to end from its own folder, as Jupyter starts it: on a runs folder and
an Optuna study given by environment, and on the repository's own logs/ when nothing is given."""

from __future__ import annotations

import shutil
from pathlib import Path

from bev360.record import SCHEMA_VERSION
from helpers import report_fixtures as fx
from helpers.ci import require_module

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


def _execute(notebook: Path, cwd: Path):
    """The notebook run by a fresh kernel whose working directory is ``cwd``, as Jupyter runs it from its folder."""
    nbformat = require_module("nbformat", "pip install nbformat nbclient ipykernel (dev extras)")
    nbclient = require_module("nbclient", "pip install nbformat nbclient ipykernel (dev extras)")
    nb = nbformat.read(notebook, as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), "commit the notebook cleared"
    nbclient.NotebookClient(
        nb, timeout=180, kernel_name="python3", resources={"metadata": {"path": str(cwd)}}
    ).execute()
    return nb


def test_dashboard_notebook_executes(tmp_path, monkeypatch):
    fake = fx.write_runs(tmp_path / "logs", pictures=0)
    url = fx.write_study(tmp_path / "gamma.db", gammas=(0.25, 3.0))
    monkeypatch.setenv("BEV360_RUNS_DIR", str(tmp_path / "logs"))
    monkeypatch.setenv("BEV360_STORAGE", url)
    monkeypatch.setenv("BEV360_STUDY", "gamma")
    nb = _execute(NOTEBOOK, cwd=NOTEBOOK.parent)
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
    # (each column names its configuration, whatever else the report adds to tell configurations apart)
    assert all(
        part in lines[1]
        for part in ("coarse_fine · efficientnet_b4", "dense · resnet101", "IoU_100", "IoU_20")
    )
    gammas = sorted(set(fx.GAMMAS) | {0.25, 3.0})
    assert [line.split()[0] for line in lines[2 : 2 + len(gammas)]] == [f"{g:g}" for g in gammas]
    # …and as HTML, with the three plots and the efficiency scatter.
    assert rich.count("<tr data-gamma=") == len(gammas)
    for name in ("gamma-iou_100", "gamma-iou_50", "gamma-iou_20", "efficiency"):
        assert f'data-plot="{name}"' in rich
    assert "eff. score" in text


def test_from_its_own_folder_the_notebook_reads_the_repository_logs(tmp_path, monkeypatch):
    """Jupyter's working directory is notebooks/: with no BEV360_RUNS_DIR the runs under <repository>/logs are read,
    and a relative SQLite storage is the repository's file, not one under notebooks/."""
    repo = tmp_path / "checkout"
    (repo / "notebooks").mkdir(parents=True)
    (repo / "pyproject.toml").write_text('[project]\nname = "bev360"\n')
    notebook = Path(shutil.copy(NOTEBOOK, repo / "notebooks" / NOTEBOOK.name))
    fake = fx.write_runs(repo / "logs", pictures=0)
    (repo / "studies").mkdir()
    fx.write_study(repo / "studies" / "gamma.db", gammas=(0.25, 3.0))
    for name in ("BEV360_RUNS_DIR", "PROJECT_ROOT"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("BEV360_STORAGE", "sqlite:///studies/gamma.db")
    monkeypatch.setenv("BEV360_STUDY", "gamma")
    nb = _execute(notebook, cwd=notebook.parent)
    text, _, errors = _outputs(nb)
    assert not errors, "\n".join(e["ename"] + ": " + e["evalue"] for e in errors)
    assert f"{len(fake.valid)} runs from {repo / 'logs'};" in text
    assert "2 complete Optuna trials" in text
    assert not (repo / "notebooks" / "studies").exists(), "the storage was looked for under notebooks/"
