"""What CI may not skip: a test that needs a program or an optional module skips locally and fails under
``CI=true``; running one test node in a child pytest, to test that rule itself. Crafted config nodes for the
"files are data" tests."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[2]


def in_ci() -> bool:
    """Whether this is a CI run (``CI=true``, as CI services set it), where nothing may skip for want of a program."""
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def missing_program(reason: str) -> None:
    """Skip the test for want of a program, or, under ``CI=true``, fail it: CI must run every test."""
    if in_ci():
        pytest.fail(
            f"{reason} (CI=true: a missing program fails the run instead of skipping it)", pytrace=False
        )
    pytest.skip(reason)


def require_module(name: str, install: str) -> ModuleType:
    """Import ``name`` for a test; without it skip locally, or, under ``CI=true``, fail (``install`` says how to get
    it). The CI-strict counterpart of ``pytest.importorskip``."""
    try:
        return importlib.import_module(name)
    except ImportError as err:
        missing_program(f"module {name} is not installed ({err}): {install}")
        raise AssertionError("unreachable: missing_program skips or fails") from err


def run_test_node(node: str, env: Mapping[str, str]) -> subprocess.CompletedProcess:
    """Run one pytest node id (relative to the repository) in a child pytest with ``env`` on top of ours."""
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", node],
        cwd=REPO,
        env={**os.environ, **env},
        capture_output=True,
        text=True,
        timeout=300,
    )


def marker_node(target: str, marker: Path) -> dict[str, Any]:
    """A ``_target_`` node that creates ``marker`` when it is instantiated (a crafted config's payload)."""
    args = {
        "builtins.open": [str(marker), "w"],
        "os.system": [f"touch {marker}"],
        "subprocess.run": [["touch", str(marker)]],
    }[target]
    return {"_target_": target, "_args_": args}
