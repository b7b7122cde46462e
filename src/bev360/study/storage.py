"""Where a study lives: a SQLite file (default), a journal file (K workers on one machine) or a database
(N machines, e.g. PostgreSQL), opened with heartbeats where the storage has them."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import optuna


def default_storage(log_dir: str | Path, study_name: str) -> str:
    """The default storage URL: a SQLite file ``<log_dir>/optuna/<study>.db``."""
    return f"sqlite:///{Path(log_dir).resolve() / 'optuna' / f'{study_name}.db'}"


def open_storage(url: str, workers: int = 1) -> optuna.storages.BaseStorage:
    """Open ``url``: ``sqlite:///``, ``journal:<file>`` or any SQLAlchemy database URL (PostgreSQL, MySQL).

    SQLite with ``workers`` > 1 is refused: concurrent writers hit "database is locked".
    """
    if url.startswith("journal:"):
        path = Path(url.removeprefix("journal:").removeprefix("//"))
        path.parent.mkdir(parents=True, exist_ok=True)
        from optuna.storages.journal import JournalFileBackend, JournalFileOpenLock

        return optuna.storages.JournalStorage(
            JournalFileBackend(str(path), lock_obj=JournalFileOpenLock(str(path)))
        )
    if url.startswith("sqlite:"):
        if workers > 1:
            raise ValueError(
                f"hydra.sweeper.storage={url}: SQLite does not take {workers} concurrent writers reliably "
                "(database is locked); use journal:logs/optuna/<study>.journal on one machine, or a PostgreSQL "
                "URL (postgresql+psycopg2://user@host/db) for several"
            )
        db = url.removeprefix("sqlite:///")
        if db and db != ":memory:":
            Path(db).parent.mkdir(parents=True, exist_ok=True)
        # a generous busy timeout: optuna-dashboard or the report may read the file while a trial writes
        return _rdb_storage(url, {"connect_args": {"timeout": 60}})
    if "://" not in url:
        raise ValueError(
            f"hydra.sweeper.storage={url!r}: not a storage URL; use sqlite:///file.db, journal:file.journal or "
            "postgresql+psycopg2://user@host:port/db"
        )
    return _rdb_storage(url, {"pool_pre_ping": True})


def _rdb_storage(url: str, engine_kwargs: dict[str, Any]) -> optuna.storages.RDBStorage:
    # Heartbeats let a worker mark trials of a crashed machine FAIL so that they stop counting as running.
    # heartbeat_interval has been "experimental" since optuna 2.9; silence the warning on every open.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        return optuna.storages.RDBStorage(
            url, engine_kwargs=engine_kwargs, heartbeat_interval=30, grace_period=120
        )
