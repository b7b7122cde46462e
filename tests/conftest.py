"""Shared fixtures: the real Hydra config on a tiny synthetic dataset, a trained run, a PostgreSQL database.

The helpers these fixtures use (and tests import directly) live in the ``helpers`` package next to this file.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest
from hydra.core.global_hydra import GlobalHydra
from omegaconf import DictConfig

from helpers.ci import missing_program
from helpers.config import (
    CONFIDENT_RUN_OVERRIDES,
    TINY_FRAMES,
    TINY_IMAGE,
    TRAINED_RUN_OVERRIDES,
    compose_config,
)
from helpers.postgres import DEFAULT_PG_BIN, pg_bin_dir, postgres_server


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A synthetic Dur360BEV root of 8 frames at 64 × 128 (generated once per session)."""
    from bev360.data import synthetic

    root = tmp_path_factory.mktemp("synthetic") / "tiny"
    synthetic.generate(
        root, frames=TINY_FRAMES, seed=0, val_fraction=0.25, image_size=TINY_IMAGE, progress=False
    )
    return root


@pytest.fixture
def compose_fast(tmp_path: Path, tiny_dataset: Path) -> Iterator[Callable[..., DictConfig]]:
    """compose(overrides, config_name="train", run="run") → config on the tiny data, run dir tmp_path/<run>."""

    def _compose(overrides: Sequence[str] = (), config_name: str = "train", run: str = "run") -> DictConfig:
        return compose_config(config_name, overrides, tiny_dataset, tmp_path / run, tmp_path / "logs")

    yield _compose
    GlobalHydra.instance().clear()


@pytest.fixture(scope="session")
def trained_run(tmp_path_factory: pytest.TempPathFactory, tiny_dataset: Path) -> dict[str, Any]:
    """Train once on the tiny data; returns the metrics and the run dir."""
    from bev360.train import train

    tmp = tmp_path_factory.mktemp("trained")
    cfg = compose_config("train", TRAINED_RUN_OVERRIDES, tiny_dataset, tmp / "run", tmp / "logs")
    try:
        metrics, objects = train(cfg)
    finally:
        GlobalHydra.instance().clear()
    return {"metrics": metrics, "summary": objects["summary"], "output_dir": tmp / "run", "tmp": tmp}


@pytest.fixture(scope="session")
def confident_run(tmp_path_factory: pytest.TempPathFactory, tiny_dataset: Path) -> dict[str, Any]:
    """Train once on the tiny data until the model is confident (``CONFIDENT_RUN_OVERRIDES``); returns the
    metrics, the run dir and its ``last.ckpt``. For tests that compare thresholded maps; ``trained_run``'s
    3-step model gives probabilities of about 0.3 to 0.7 everywhere."""
    from bev360.train import train

    tmp = tmp_path_factory.mktemp("confident")
    cfg = compose_config("train", CONFIDENT_RUN_OVERRIDES, tiny_dataset, tmp / "run", tmp / "logs")
    try:
        metrics, objects = train(cfg)
    finally:
        GlobalHydra.instance().clear()
    ckpt = tmp / "run" / "checkpoints" / "last.ckpt"
    assert ckpt.is_file(), f"the confident run wrote no {ckpt}"
    return {"metrics": metrics, "summary": objects["summary"], "output_dir": tmp / "run", "ckpt": ckpt}


@pytest.fixture
def postgres_url() -> Iterator[str]:
    """SQLAlchemy URL (with its password) of a throw-away PostgreSQL database; skips when the server binaries or
    psycopg2 are absent, and fails instead under ``CI=true``."""
    if pg_bin_dir() is None:
        missing_program(
            f"PostgreSQL server binaries not found (looked in $PG_BIN, or {DEFAULT_PG_BIN} and PATH); "
            "install them with `apt-get install postgresql` to run this test"
        )
    try:
        import psycopg2  # noqa: F401  (only whether it imports)
    except ImportError:
        missing_program("psycopg2 is needed for postgresql+psycopg2:// URLs: pip install psycopg2-binary")
    with postgres_server() as url:
        yield url
