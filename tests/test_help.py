"""Every command answers ``--help`` with exit status 0 and says what it is for."""

from __future__ import annotations

import subprocess
import sys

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


@pytest.mark.slow
@pytest.mark.parametrize("module", sorted(COMMANDS))
def test_every_command_answers_help(module: str) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", f"bev360.{module}", "--help"], capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "Traceback" not in proc.stdout + proc.stderr
    assert COMMANDS[module] in proc.stdout
