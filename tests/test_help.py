"""Every command answers ``--help`` with exit status 0 and says what it is for."""

from __future__ import annotations

import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import pytest

#: module → a word its help text must show (Hydra apps list their config groups; argparse ones their options).
COMMANDS = {
    "train": "experiment:",
    "eval": "ckpt_path",
    "predict": "ckpt_path",
    "export": "format",
    "bench": "bench:",
    "data": "synth",
    "report": "--out",
    "sweep": "hparams_search",
    "gpu_check": "--budget-s",
}
#: Help processes run at once: each is mostly the import of torch and Lightning, so running them side by side
#: overlaps their file reads and fills every core, while a bound keeps the memory of a few interpreters.
PARALLEL = 4


def _help(module: str) -> subprocess.CompletedProcess[str]:
    """``python -m bev360.<module> --help``, as a user runs it."""
    return subprocess.run(
        [sys.executable, "-m", f"bev360.{module}", "--help"], capture_output=True, text=True, timeout=300
    )


@pytest.fixture(scope="module")
def answers() -> dict[str, subprocess.CompletedProcess[str]]:
    """Each command's ``--help`` run, all started together (they are independent processes)."""
    with ThreadPoolExecutor(max_workers=PARALLEL) as pool:
        return dict(zip(sorted(COMMANDS), pool.map(_help, sorted(COMMANDS)), strict=True))


@pytest.mark.slow
@pytest.mark.parametrize("module", sorted(COMMANDS))
def test_every_command_answers_help(
    module: str, answers: dict[str, subprocess.CompletedProcess[str]]
) -> None:
    proc = answers[module]
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "Traceback" not in proc.stdout + proc.stderr
    assert COMMANDS[module] in proc.stdout
