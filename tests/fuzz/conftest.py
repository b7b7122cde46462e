"""Hypothesis settings of the fuzz tests: one fixed, database-free profile, so every run tries the same inputs.

``derandomize=True`` draws the examples from a seed derived from each test, so CI and a laptop see the same
inputs and a failure reproduces; ``database=None`` replays no examples saved by an earlier run, so a run depends
on the code alone (Hypothesis still caches constants under the ignored ``.hypothesis/``). No deadline: the
machines are shared, and the tests assert what a parser does, not how fast. A failing example found here is
kept as an ``@example`` on its property.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

settings.register_profile(
    "ci",
    derandomize=True,
    database=None,
    deadline=None,
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile("ci")


@pytest.fixture(scope="module")
def scratch(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder kept for a whole module: Hypothesis runs each example of a test in the same function call."""
    return tmp_path_factory.mktemp("fuzz")
