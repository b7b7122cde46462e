"""A throw-away PostgreSQL cluster for tests: initdb in a temp dir, a free localhost port, torn down after use.

PostgreSQL refuses to run as root, so under root the server commands run as the ``postgres`` system user on a
directory owned by it. The server asks for a password (scram-sha-256; a fresh random one per server, in the URL it
yields), so the tests see a password travel wherever the storage URL goes. Tests that need the server use the
``postgres_url`` fixture of conftest.py; it skips (with the reason) only when the PostgreSQL binaries are not
installed, and fails instead under ``CI=true`` (``helpers.ci.missing_program``).
"""

from __future__ import annotations

import os
import pwd
import secrets
import shlex
import shutil
import socket
import subprocess
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

#: Where Debian/Ubuntu's postgresql-15 package puts the server binaries; $PG_BIN overrides it.
DEFAULT_PG_BIN = "/usr/lib/postgresql/15/bin"
SERVER_USER = "postgres"


def pg_bin_dir() -> Path | None:
    """The directory holding initdb/pg_ctl ($PG_BIN alone when set; else the PostgreSQL 15 dir or PATH), or None."""
    if os.environ.get("PG_BIN"):
        candidates = [os.environ["PG_BIN"]]  # an explicit choice: no silent fallback to another install
    else:
        candidates = [DEFAULT_PG_BIN]
        on_path = shutil.which("pg_ctl")
        if on_path:
            candidates.append(str(Path(on_path).parent))
    for candidate in candidates:
        if candidate and (Path(candidate) / "initdb").is_file() and (Path(candidate) / "pg_ctl").is_file():
            return Path(candidate)
    return None


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _as_server_user(cmd: list[str]) -> list[str]:
    # The server refuses to start as root; drop to the postgres system user only when we are root.
    if os.geteuid() != 0:
        return cmd
    runuser = shutil.which("runuser")
    if runuser:
        return [runuser, "-u", SERVER_USER, "--", *cmd]
    return ["su", SERVER_USER, "-s", "/bin/sh", "-c", shlex.join(cmd)]


def _run(cmd: list[str], what: str, env: dict[str, str] | None = None) -> None:
    full_env = {**os.environ, **(env or {})}
    proc = subprocess.run(_as_server_user(cmd), capture_output=True, text=True, timeout=120, env=full_env)
    if proc.returncode != 0:
        raise RuntimeError(
            f"{what} failed (exit {proc.returncode}): {' '.join(cmd)}\n{proc.stdout}\n{proc.stderr}"
        )


@contextmanager
def postgres_server(database: str = "optuna") -> Iterator[str]:
    """Start a fresh PostgreSQL cluster with one database and a password; yield its SQLAlchemy URL (password
    included); stop and delete it."""
    bin_dir = pg_bin_dir()
    if bin_dir is None:
        raise FileNotFoundError(
            f"no PostgreSQL server binaries (initdb, pg_ctl) in $PG_BIN, {DEFAULT_PG_BIN} or PATH"
        )
    base = Path(tempfile.mkdtemp(prefix="bev360-pg-"))
    data_dir, sock_dir = base / "data", base / "sock"
    sock_dir.mkdir()
    if os.geteuid() == 0:
        user = pwd.getpwnam(SERVER_USER)
        for path in (base, sock_dir):
            os.chown(path, user.pw_uid, user.pw_gid)
    port = free_port()
    password = secrets.token_urlsafe(12)
    pwfile = base / "pwfile"
    pwfile.write_text(password + "\n")
    if os.geteuid() == 0:
        os.chown(pwfile, user.pw_uid, user.pw_gid)
    started = False
    try:
        _run(
            [
                str(bin_dir / "initdb"),
                "-D",
                str(data_dir),
                "-U",
                "postgres",
                "-A",
                "scram-sha-256",
                f"--pwfile={pwfile}",
                "-E",
                "UTF8",
                "--no-sync",
            ],
            "initdb",
        )
        options = f"-p {port} -k {sock_dir} -c listen_addresses=127.0.0.1 -c fsync=off"
        _run(
            [
                str(bin_dir / "pg_ctl"),
                "-D",
                str(data_dir),
                "-o",
                options,
                "-l",
                str(base / "server.log"),
                "-w",
                "start",
            ],
            "pg_ctl start",
        )
        started = True
        _run(
            [str(bin_dir / "createdb"), "-h", "127.0.0.1", "-p", str(port), "-U", "postgres", database],
            "createdb",
            env={"PGPASSWORD": password},
        )
        yield f"postgresql+psycopg2://postgres:{password}@127.0.0.1:{port}/{database}"
    finally:
        if started:
            _run([str(bin_dir / "pg_ctl"), "-D", str(data_dir), "-m", "fast", "-w", "stop"], "pg_ctl stop")
        shutil.rmtree(base, ignore_errors=True)
