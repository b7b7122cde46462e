"""Fixtures of the data-layer tests: a small synthetic set shared by a module's tests, and a copy to damage."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from bev360.data import synthetic as S

SMALL = (160, 320)


@pytest.fixture(scope="module")
def small_set(tmp_path_factory) -> Path:
    return S.generate(tmp_path_factory.mktemp("cli") / "set", 4, seed=2, image_size=SMALL, progress=False)


@pytest.fixture()
def copy_of(small_set: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(small_set, tmp_path / "copy"))
