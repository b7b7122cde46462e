"""The wheel carries the whole package, the Hydra config tree and the study specs (pyproject.toml)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from bev360.runs import CONFIG_DIR, SWEEPS_DIR

REPO = Path(__file__).resolve().parents[1]

tomllib = pytest.importorskip("tomllib") if sys.version_info >= (3, 11) else pytest.importorskip("tomli")


def _setuptools() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]


def test_every_python_package_and_config_group_is_listed_for_the_wheel():
    listed = set(_setuptools()["packages"])
    src = REPO / "src"
    python = {".".join(p.parent.relative_to(src).parts) for p in src.rglob("__init__.py")}
    groups = {"bev360.conf"} | {f"bev360.conf.{d.name}" for d in (REPO / "conf").iterdir() if d.is_dir()}
    assert listed == python | groups | {"bev360.sweeps"}, (
        "update [tool.setuptools] packages in pyproject.toml"
    )


def test_config_and_spec_folders_map_to_the_repository_ones():
    tool = _setuptools()
    assert tool["package-dir"] == {"": "src", "bev360.conf": "conf", "bev360.sweeps": "sweeps"}
    assert "*.yaml" in tool["package-data"]["*"]
    # in a checkout the code reads the repository's folders (an installed wheel reads its own copies)
    assert CONFIG_DIR == REPO / "conf" and SWEEPS_DIR == REPO / "sweeps"
    assert (CONFIG_DIR / "train.yaml").is_file() and (SWEEPS_DIR / "gamma_grid.yaml").is_file()
