"""open_storage: one worker per SQLite file, journal files for several, an explained refusal of a bare path;
passwords masked wherever a URL is shown; a corrupt or locked storage is one clear error (exit status 2)."""

from __future__ import annotations

import sqlite3
import subprocess
import sys
from pathlib import Path

import optuna
import pytest

from bev360.study import StorageError, display_url, open_storage, print_study
from helpers.ci import run_test_node

REPO = Path(__file__).resolve().parents[2]


def test_sqlite_refuses_several_workers_and_unknown_urls_are_explained(tmp_path):
    with pytest.raises(ValueError, match="journal:"):
        open_storage(f"sqlite:///{tmp_path}/s.db", workers=2)
    with pytest.raises(ValueError, match="not a storage URL"):
        open_storage("study.db")
    assert isinstance(
        open_storage(f"journal:{tmp_path}/j.journal", workers=2), optuna.storages.JournalStorage
    )


def test_storage_urls_are_shown_without_their_password():
    url = "postgresql+psycopg2://bev:s3cr3t-pw@db.example:5432/optuna"
    assert display_url(url) == "postgresql+psycopg2://bev:***@db.example:5432/optuna"
    assert display_url("journal:logs/s.journal") == "journal:logs/s.journal"
    assert display_url("sqlite:////tmp/s.db") == "sqlite:////tmp/s.db"
    # a server that is not there: the error names it, masked
    with pytest.raises(StorageError, match=r"bev:\*\*\*@127\.0\.0\.1:1") as err:
        open_storage("postgresql+psycopg2://bev:s3cr3t-pw@127.0.0.1:1/optuna")
    assert "bev:***@127.0.0.1:1" in str(err.value) and "s3cr3t-pw" not in str(err.value)


@pytest.mark.filterwarnings("ignore:Heartbeat of storage:UserWarning")  # the test asks, as the sweeper does
def test_trial_table_and_dashboard_hint_mask_the_password(tmp_path, capsys):
    study = optuna.create_study(storage=open_storage(f"sqlite:///{tmp_path}/s.db"), study_name="g")
    study.enqueue_trial({"g": 1.0})
    trial = study.ask()
    trial.suggest_float("g", 0.0, 5.0)
    study.tell(trial, 0.5)
    # print_study only shows the URL it is given, so a fake one with a password serves
    print_study(study, "postgresql+psycopg2://bev:s3cr3t-pw@db:5432/optuna", "val/iou_100")
    out = capsys.readouterr().out
    assert "s3cr3t-pw" not in out
    assert "study g (postgresql+psycopg2://bev:***@db:5432/optuna)" in out
    hint = "dashboard: python -m bev360.study.dashboard --storage"
    assert f"{hint} 'postgresql+psycopg2://bev:${{oc.env:BEV360_STORAGE_PASSWORD}}@db:5432/optuna'" in out


def test_the_dashboard_resolves_the_password_in_process_and_names_a_bad_storage(
    tmp_path, monkeypatch, capsys
):
    from bev360.study import dashboard

    db = tmp_path / "s.db"
    optuna.create_study(storage=open_storage(f"sqlite:///{db}"), study_name="g")
    monkeypatch.setenv("BEV360_DB_DIR", str(tmp_path))
    assert dashboard.main(["--storage", "sqlite:///${oc.env:BEV360_DB_DIR}/s.db"], serve=False) == 0
    assert f"sqlite:///{db}" in capsys.readouterr().out
    monkeypatch.delenv("BEV360_DB_DIR")
    with pytest.raises(SystemExit, match="^2$") as unset:
        dashboard.main(["--storage", "sqlite:///${oc.env:BEV360_DB_DIR}/s.db"], serve=False)
    (tmp_path / "bad.db").write_bytes(b"not a database" * 100)
    with pytest.raises(SystemExit, match="^2$") as corrupt:
        dashboard.main(["--storage", f"sqlite:///{tmp_path}/bad.db"], serve=False)
    err = capsys.readouterr().err
    assert unset.value.code == corrupt.value.code == 2
    assert "BEV360_DB_DIR" in err and "bad.db" in err and "Traceback" not in err


# ------------------------------------------------------------------ a storage that cannot be read, via the CLIs
def corrupt_sqlite(tmp_path):
    path = tmp_path / "study.db"
    path.write_bytes(b"this is no SQLite database at all" * 40)
    return f"sqlite:///{path}", str(path), None


def garbage_journal(tmp_path):
    path = tmp_path / "study.journal"
    path.write_text('{"op_code": 0, "worker_id": \n%% not json\n')
    return f"journal:{path}", str(path), None


def locked_sqlite(tmp_path):
    path = tmp_path / "study.db"
    optuna.create_study(study_name="s", storage=open_storage(f"sqlite:///{path}"))
    holder = sqlite3.connect(path, isolation_level=None)
    holder.execute("BEGIN EXCLUSIVE")  # held until the test closes it: every other connection waits
    return f"sqlite:///{path}", str(path), holder


CLIS = {
    "sweep": lambda tmp, url: [
        "bev360.sweep",
        f"paths.log_dir={tmp}/logs",
        f"hydra.sweeper.storage={url}",
        "hydra.sweeper.study_name=s",
        "hydra.sweeper.storage_timeout=1",
    ],
    "report": lambda tmp, url: [
        "bev360.report",
        "--storage",
        url,
        "--study",
        "s",
        "--storage-timeout",
        "1",
        "--out",
        f"{tmp}/r.html",
    ],
}


@pytest.mark.parametrize("fault", [corrupt_sqlite, garbage_journal, locked_sqlite], ids=lambda f: f.__name__)
@pytest.mark.parametrize("cli", sorted(CLIS))
def test_unreadable_storage_is_a_clear_error_with_exit_status_2(tmp_path, cli, fault):
    url, path, holder = fault(tmp_path)
    try:
        proc = subprocess.run(
            [sys.executable, "-m", *CLIS[cli](tmp_path, url)],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=300,
        )
    finally:
        if holder is not None:
            holder.close()
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert path in proc.stderr and "Traceback" not in proc.stderr + proc.stdout
    expected = {"locked_sqlite": "locked", "corrupt_sqlite": "not a database", "garbage_journal": "journal"}
    assert expected[fault.__name__] in proc.stderr
    assert not (tmp_path / "logs" / "optuna" / "s").exists() or not any((tmp_path / "logs").rglob("trial_*"))


# ------------------------------------------------------------------ CI runs every PostgreSQL test
@pytest.mark.parametrize("ci", ["true", ""], ids=["ci-fails", "local-skips"])
def test_missing_postgresql_fails_under_ci_and_skips_otherwise(tmp_path, ci):
    (tmp_path / "empty").mkdir()  # PG_BIN pointed at a folder without initdb / pg_ctl
    node = "tests/study/test_sweeper.py::test_two_workers_on_postgresql_run_every_trial_exactly_once"
    proc = run_test_node(node, {"PG_BIN": str(tmp_path / "empty"), "CI": ci})
    if ci:
        assert proc.returncode == 1 and "1 error" in proc.stdout, proc.stdout[-2000:]
        assert "PostgreSQL server binaries not found" in proc.stdout and "CI=true" in proc.stdout
    else:
        assert proc.returncode == 0 and "1 skipped" in proc.stdout, proc.stdout[-2000:]
