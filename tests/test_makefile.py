"""The Makefile's install rule: a first install on a disk with too little space stops before pip runs."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

from helpers.ci import missing_program

ROOT = Path(__file__).resolve().parents[1]


def _fake(path: Path, body: str) -> None:
    path.write_text("#!/bin/sh\n" + body)
    path.chmod(0o755)


@pytest.fixture
def sandbox(tmp_path: Path) -> Path:
    """A copy of the Makefile beside a fake .venv (python without torch, pip that logs) and a fake `df`."""
    if shutil.which("make") is None:
        missing_program("GNU make is needed to test the Makefile")
    shutil.copy(ROOT / "Makefile", tmp_path / "Makefile")
    (tmp_path / "pyproject.toml").write_text("[project]\nname = 'x'\n")
    bin_dir = tmp_path / ".venv" / "bin"
    bin_dir.mkdir(parents=True)
    _fake(bin_dir / "python", "exit 1\n")  # `import torch` fails: a first install
    _fake(bin_dir / "pip", f'echo "pip $*" >> {tmp_path / "pip.log"}\n')
    fake_bin = tmp_path / "fakebin"
    fake_bin.mkdir()
    return tmp_path


def _make(sandbox: Path, free_kib: int) -> subprocess.CompletedProcess[str]:
    _fake(
        sandbox / "fakebin" / "df",
        f'echo "Filesystem 1024-blocks Used Available Capacity Mounted on"\necho "/dev/x 999999999 0 {free_kib} 1% /"\n',
    )
    env = {**os.environ, "PATH": f"{sandbox / 'fakebin'}:{os.environ['PATH']}"}
    env.pop("NEED_FREE_GB", None)
    return subprocess.run(
        ["make", "-C", str(sandbox), ".venv/.installed"], capture_output=True, text=True, env=env, timeout=60
    )


def test_a_first_install_on_a_full_disk_stops_before_pip_with_the_figures(sandbox: Path) -> None:
    proc = _make(sandbox, free_kib=2 * 1024 * 1024)  # 2 GB free
    assert proc.returncode != 0
    assert "2 GB free on the disk of .venv" in proc.stderr and "needs about 8 GB" in proc.stderr
    assert not (sandbox / "pip.log").exists()
    assert not (sandbox / ".venv" / ".installed").exists()


def test_with_room_the_install_runs_pip_without_its_cache(sandbox: Path) -> None:
    _fake(
        sandbox / ".venv" / "bin" / "pip", f'echo "pip $* cache=$PIP_NO_CACHE_DIR" >> {sandbox / "pip.log"}\n'
    )
    proc = _make(sandbox, free_kib=50 * 1024 * 1024)
    assert proc.returncode == 0, proc.stderr
    calls = (sandbox / "pip.log").read_text().splitlines()
    assert calls[0].startswith("pip install -q torch==") and calls[-1].startswith("pip install -q -e .[dev]")
    assert all(c.endswith("cache=1") for c in calls)
    assert (sandbox / ".venv" / ".installed").exists()


def test_test_fast_deselects_the_slow_tests_and_test_runs_them(sandbox: Path) -> None:
    # an installed sandbox: the stamp is newer than pyproject.toml, so only the pytest lines are left to run
    (sandbox / ".venv" / ".installed").touch()
    _fake(sandbox / ".venv" / "bin" / "python", f'echo "python $*" >> {sandbox / "python.log"}\n')
    env = {**os.environ, "PATH": f"{sandbox / 'fakebin'}{os.pathsep}{os.environ['PATH']}"}
    for target in ("test-fast", "help"):
        proc = subprocess.run(
            ["make", target], cwd=sandbox, env=env, capture_output=True, text=True, timeout=60
        )
        assert proc.returncode == 0, proc.stderr
    assert (sandbox / "python.log").read_text().splitlines() == [
        "python -m pytest -q -n 2 --dist loadfile -m not slow"
    ]
    assert "make test-fast" in proc.stdout and "not slow" in proc.stdout
    dry = subprocess.run(
        ["make", "-n", "test"], cwd=sandbox, env=env, capture_output=True, text=True, timeout=60
    )
    pytest_line = next(line for line in dry.stdout.splitlines() if "-m pytest" in line)
    assert "-m pytest -q -n 2 --dist loadfile" in pytest_line and "slow" not in pytest_line
