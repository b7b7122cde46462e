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

from helpers.config import TINY_FRAMES, TINY_IMAGE, TRAINED_RUN_OVERRIDES, compose_config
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


@pytest.fixture
def postgres_url() -> Iterator[str]:
    """SQLAlchemy URL of a throw-away PostgreSQL database (skips when the server binaries are absent)."""
    if pg_bin_dir() is None:
        pytest.skip(
            f"PostgreSQL server binaries not found (looked in $PG_BIN, {DEFAULT_PG_BIN}, PATH); "
            "install them with `apt-get install postgresql` to run this test"
        )
    pytest.importorskip("psycopg2", reason="psycopg2 is needed for postgresql+psycopg2:// URLs")
    with postgres_server() as url:
        yield url
