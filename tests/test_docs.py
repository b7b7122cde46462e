"""The documentation site builds with ``mkdocs build --strict`` (API pages from the docstrings), a broken link fails
that build, and every relative link of the README points at a file that exists."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from helpers.ci import require_module

REPO = Path(__file__).resolve().parents[1]
README_LINK = re.compile(r"\]\(([^)\s]+)\)")


def _build(config: Path, site: Path) -> subprocess.CompletedProcess[str]:
    """``mkdocs build --strict`` of ``config`` into ``site``, in its own process, as ``make docs`` runs it."""
    require_module("mkdocs", "pip install -e '.[docs]'")
    require_module("mkdocstrings_handlers.python", "pip install -e '.[docs]'")
    return subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(config), "-d", str(site)],
        capture_output=True,
        text=True,
        timeout=300,
        env={"NO_MKDOCS_2_WARNING": "1", "PATH": "/usr/bin:/bin", "HOME": str(site.parent)},
    )


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """The site of the repository's own mkdocs.yml and docs/, built once for this module in a temporary folder."""
    site = tmp_path_factory.mktemp("docs") / "site"
    done = _build(REPO / "mkdocs.yml", site)
    assert done.returncode == 0, done.stdout + done.stderr
    return site


def test_the_site_builds_strict_with_the_api_pages(site):
    for page in ("index.html", "commands/index.html", "results/index.html", "reliability/index.html"):
        assert (site / page).is_file(), page
    # mkdocstrings rendered the docstrings: each public object gets an anchor named by its dotted path
    api = (site / "api" / "geometry" / "index.html").read_text(encoding="utf-8")
    assert 'id="bev360.geometry.DualFisheyeCamera"' in api
    assert 'id="bev360.geometry.BEVGrid.crop"' in api
    # …and their text: the camera's one-line docstring, as written in src/bev360/geometry/camera.py
    assert (
        "Two back-to-back fisheye lenses sharing one centre, imaged side by side in one upright frame." in api
    )
    models = (site / "api" / "models" / "index.html").read_text(encoding="utf-8")
    assert 'id="bev360.models.BEVNet.from_pretrained"' in models


def test_a_broken_link_fails_the_strict_build(tmp_path):
    # a copy of the docs with one page linking to a page that does not exist; src/ is the repository's own
    shutil.copytree(REPO / "docs", tmp_path / "docs", ignore=shutil.ignore_patterns("bench"))
    shutil.copy(REPO / "mkdocs.yml", tmp_path / "mkdocs.yml")
    (tmp_path / "src").symlink_to(REPO / "src", target_is_directory=True)
    with (tmp_path / "docs" / "index.md").open("a", encoding="utf-8") as f:
        f.write("\nSee [the missing page](no-such-page.md).\n")
    done = _build(tmp_path / "mkdocs.yml", tmp_path / "site")
    assert done.returncode != 0
    assert "no-such-page.md" in done.stdout + done.stderr


def test_every_relative_readme_link_exists():
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    targets = [t for t in README_LINK.findall(readme) if "://" not in t and not t.startswith("#")]
    assert targets, "the README links to the docs pages"
    missing = [t for t in targets if not (REPO / t.split("#", 1)[0]).exists()]
    assert not missing, f"README links to missing files: {missing}"


def test_the_readme_stays_a_front_door():
    lines = (REPO / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 250, f"README.md has {len(lines)} lines; move details into docs/"
