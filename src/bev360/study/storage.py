"""Where a study lives: a SQLite file (default), a journal file (K workers on one machine) or a database
(N machines, e.g. PostgreSQL), opened with heartbeats where the storage has them; how a storage URL is shown
(never with its password) and how a storage that cannot be read is reported (:class:`StorageError`)."""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import optuna

#: Seconds a worker waits for a SQLite file another process holds locked before it gives up.
DEFAULT_TIMEOUT_S = 60.0
#: Heartbeats of database storages: interval and the silence after which a RUNNING trial counts as dead.
DEFAULT_HEARTBEAT_S = 30
DEFAULT_GRACE_S = 120


class StorageError(RuntimeError):
    """A study storage that cannot be opened or read (corrupt, locked, unreachable); the message names it."""


def default_storage(log_dir: str | Path, study_name: str) -> str:
    """The default storage URL: a SQLite file ``<log_dir>/optuna/<study>.db``."""
    return f"sqlite:///{Path(log_dir).resolve() / 'optuna' / f'{study_name}.db'}"


def resolve_url(text: str, key: str = "storage") -> str:
    """A storage URL with its ``${oc.env:VAR}`` interpolations resolved (OmegaConf, as the sweeper's config does).

    The documented way to keep a password off command lines: ``postgresql://user:${oc.env:VAR}@host/db``. An unset
    variable is a ``ValueError`` naming ``key`` and the variable.
    """
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    if "${" not in text:
        return text
    try:
        return str(OmegaConf.create({"storage": text}).storage)
    except OmegaConfBaseException as err:
        raise ValueError(f"{key} {text}: {str(err).splitlines()[0]}") from None


def display_url(url: str) -> str:
    """``url`` fit to print or log: a database URL's password shown as ``***`` (by SQLAlchemy's own renderer)."""
    if "://" not in url or url.startswith("journal:"):
        return url
    import sqlalchemy.engine
    import sqlalchemy.exc

    try:
        return sqlalchemy.engine.make_url(url).render_as_string(hide_password=True)
    except (sqlalchemy.exc.ArgumentError, ValueError):
        # Not parseable, so its parts are unknown: show the scheme alone rather than risk a password.
        return f"{url.split('://', 1)[0]}://<unparseable URL>"


def _hide_secret(text: str, url: str) -> str:
    """``text`` (e.g. a driver's error message) with ``url`` and its password masked."""
    shown = display_url(url)
    text = text.replace(url, shown)
    if "://" in url and not url.startswith("journal:"):
        import sqlalchemy.engine
        import sqlalchemy.exc

        try:
            password = sqlalchemy.engine.make_url(url).password
        except (sqlalchemy.exc.ArgumentError, ValueError):
            password = None
        if password:
            text = text.replace(str(password), "***")
    return text


def journal_path(url: str) -> Path:
    """The file of a ``journal:<file>`` URL."""
    return Path(url.removeprefix("journal:").removeprefix("//"))


def lease_dir(url: str) -> Path | None:
    """Where the workers of a file storage keep their lease files (beside the file); None for a database server."""
    if url.startswith("journal:"):
        path = journal_path(url)
    elif url.startswith("sqlite:///") and url != "sqlite:///:memory:":
        path = Path(url.removeprefix("sqlite:///"))
    else:
        return None
    return path.parent / f"{path.name}.leases"


def _reason(err: BaseException) -> str:
    import sqlalchemy.exc

    if isinstance(err, sqlalchemy.exc.DBAPIError) and err.orig is not None:
        return str(err.orig).strip().splitlines()[0]
    return str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__


def _advice(reason: str, url: str) -> str:
    low = reason.lower()
    if "locked" in low:
        return (
            "another process holds it locked (a sweep, optuna-dashboard, a report); wait for it to finish, or "
            "give a longer wait with hydra.sweeper.storage_timeout / --storage-timeout"
        )
    if "not a database" in low or "malformed" in low or url.startswith("journal:"):
        return (
            "it is corrupt or not an Optuna study: restore it, or move it aside (a sweep then starts afresh)"
        )
    return "check the URL, that the database server is up, and the credentials"


@contextmanager
def storage_errors(url: str) -> Iterator[None]:
    """Turn a database error raised inside the block into a :class:`StorageError` that names the storage."""
    import sqlalchemy.exc

    try:
        yield
    except sqlalchemy.exc.SQLAlchemyError as err:
        reason = _hide_secret(_reason(err), url)
        raise StorageError(f"Optuna storage {display_url(url)}: {reason}; {_advice(reason, url)}") from None


def open_storage(
    url: str,
    workers: int = 1,
    *,
    timeout: float = DEFAULT_TIMEOUT_S,
    heartbeat_interval: int = DEFAULT_HEARTBEAT_S,
    grace_period: int = DEFAULT_GRACE_S,
    stale_trial_callback: Callable[[optuna.Study, optuna.trial.FrozenTrial], None] | None = None,
) -> optuna.storages.BaseStorage:
    """Open ``url``: ``sqlite:///``, ``journal:<file>`` or any SQLAlchemy database URL (PostgreSQL, MySQL).

    SQLite with ``workers`` > 1 is refused: concurrent writers hit "database is locked". ``timeout`` is how long
    a SQLite reader waits for a lock; database storages send heartbeats every ``heartbeat_interval`` s, and a
    RUNNING trial silent for ``grace_period`` s is failed and handed to ``stale_trial_callback``. A storage that
    cannot be read raises :class:`StorageError`.
    """
    if url.startswith("journal:"):
        path = journal_path(url)
        path.parent.mkdir(parents=True, exist_ok=True)
        from optuna.storages.journal import JournalFileBackend, JournalFileOpenLock

        try:  # the constructor replays the whole file
            return optuna.storages.JournalStorage(
                JournalFileBackend(str(path), lock_obj=JournalFileOpenLock(str(path)))
            )
        except (ValueError, KeyError, TypeError, AttributeError, IndexError) as err:
            raise StorageError(
                f"Optuna storage {url}: not a readable Optuna journal ({type(err).__name__}: {_reason(err)}); "
                f"{_advice('', url)}"
            ) from None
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
        # a generous busy timeout by default: optuna-dashboard or the report may read the file while a trial writes
        kwargs: dict[str, Any] = {"connect_args": {"timeout": timeout}}
    elif "://" not in url:
        raise ValueError(
            f"hydra.sweeper.storage={display_url(url)!r}: not a storage URL; use sqlite:///file.db, "
            "journal:file.journal or postgresql+psycopg2://user@host:port/db"
        )
    else:
        kwargs = {"pool_pre_ping": True}
    # Heartbeats let a worker mark trials of a crashed machine FAIL so that they stop counting as running.
    # heartbeat_interval and the retry callback are "experimental" in optuna; silence the warning on every open.
    with warnings.catch_warnings(), storage_errors(url):
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        return optuna.storages.RDBStorage(
            url,
            engine_kwargs=kwargs,
            heartbeat_interval=heartbeat_interval,
            grace_period=grace_period,
            heartbeat_stale_trial_callback=stale_trial_callback,
        )
