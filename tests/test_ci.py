"""CI runs everything: ``.ci/run`` sets ``CI=true``, under which a missing optional module fails instead of skipping;
every ``pytest.raises`` in the suite says which message it expects."""

from __future__ import annotations

import ast
import os
import stat
import subprocess
from pathlib import Path

import pytest

from helpers.ci import REPO, require_module

TESTS = REPO / "tests"


def test_ci_run_exports_ci_true_and_runs_make_test(tmp_path: Path) -> None:
    # a stand-in `make` first on PATH records what .ci/run hands it
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    seen = tmp_path / "seen.txt"
    fake = bin_dir / "make"
    fake.write_text(f'#!/bin/sh\necho "CI=$CI args=$*" > {seen}\n')
    fake.chmod(fake.stat().st_mode | stat.S_IXUSR)
    env = {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}"}
    env.pop("CI", None)
    proc = subprocess.run(
        ["bash", str(REPO / ".ci" / "run")], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr
    assert seen.read_text().split() == ["CI=true", "args=test"]


def test_a_present_module_is_returned() -> None:
    assert require_module("json", "part of Python").dumps([1]) == "[1]"


def test_a_missing_module_fails_under_ci(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match=r"no_such_module_bev360.*pip install it.*CI=true"):
        require_module("no_such_module_bev360", "pip install it")


def test_a_missing_module_skips_outside_ci(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("CI", raising=False)
    with pytest.raises(
        pytest.skip.Exception, match=r"module no_such_module_bev360 is not installed.*pip install"
    ):
        require_module("no_such_module_bev360", "pip install it")


def _raises_without_match(source: str) -> list[int]:
    """Line numbers of ``pytest.raises(...)`` calls in ``source`` that pass no ``match=``."""
    return [
        node.lineno
        for node in ast.walk(ast.parse(source))
        if isinstance(node, ast.Call)
        and isinstance(node.func, ast.Attribute)
        and node.func.attr == "raises"
        and isinstance(node.func.value, ast.Name)
        and node.func.value.id == "pytest"
        and not any(k.arg == "match" for k in node.keywords)
    ]


def test_the_checker_finds_a_raises_without_match() -> None:
    source = "import pytest\nwith pytest.raises(ValueError):\n    pass\nwith pytest.raises(KeyError, match='k'):\n    pass\n"
    assert _raises_without_match(source) == [2]


def test_every_pytest_raises_in_the_suite_names_its_message() -> None:
    missing = [
        f"{path.relative_to(REPO)}:{line}"
        for path in sorted(TESTS.rglob("*.py"))
        for line in _raises_without_match(path.read_text())
    ]
    assert missing == [], "add match= to pytest.raises at " + ", ".join(missing)
