"""The wheel carries the whole package, the Hydra config tree and the study specs (pyproject.toml)."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from bev360.runs import CONFIG_DIR, SWEEPS_DIR
from helpers.ci import require_module

REPO = Path(__file__).resolve().parents[1]

tomllib = require_module("tomllib" if sys.version_info >= (3, 11) else "tomli", "pip install tomli")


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


# ---------------------------------------------------------------------------------------------- dependencies
# Lightning 2.6.2 and 2.6.3 were malicious releases (GHSA-w37p-236h-pfx3, a credential stealer run on import);
# 2.6.6 fixes code execution in load_from_checkpoint. Nothing below 2.6.6 may be installable.
LIGHTNING_BAD = ("2.4.0", "2.6.1", "2.6.2", "2.6.3", "2.6.5")
LOCK = REPO / "requirements" / "constraints.txt"


def _requirements(pyproject: str, extras: bool = False) -> list[Requirement]:
    project = tomllib.loads(pyproject)["project"]
    deps = list(project["dependencies"])
    if extras:
        deps += [d for group in project.get("optional-dependencies", {}).values() for d in group]
    return [Requirement(d) for d in deps]


def _pins(lock: str) -> dict[str, str]:
    """``name -> version`` of every ``name==version`` line of a constraints file (comments skipped)."""
    pins = {}
    for line in lock.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        req = Requirement(line)
        (spec,) = req.specifier  # a lock line pins exactly one version
        assert spec.operator == "==", f"{LOCK.name}: {line!r} is not a pin"
        pins[canonicalize_name(req.name)] = spec.version
    return pins


def lightning_problems(pyproject: str) -> list[str]:
    """What is wrong with pyproject's lightning requirement (empty: nothing)."""
    (req,) = [r for r in _requirements(pyproject) if canonicalize_name(r.name) == "lightning"]
    problems = [f"lightning{req.specifier} allows {v}" for v in LIGHTNING_BAD if req.specifier.contains(v)]
    # named exclusions too, so a later lower floor cannot let the malicious releases back in
    problems += [
        f"lightning{req.specifier} lacks {x}"
        for x in ("!=2.6.2", "!=2.6.3")
        if x not in map(str, req.specifier)
    ]
    if not req.specifier.contains("2.6.6"):
        problems.append(f"lightning{req.specifier} refuses 2.6.6, the fixed release")
    return problems


def lock_problems(pyproject: str, lock: str) -> list[str]:
    """Every requirement of pyproject (all extras) that the lock does not pin, or pins outside its bounds."""
    pins = _pins(lock)
    problems = []
    for req in _requirements(pyproject, extras=True):
        version = pins.get(canonicalize_name(req.name))
        if version is None:
            problems.append(f"{req.name} is not pinned")
        elif not req.specifier.contains(version, prereleases=True):
            problems.append(f"{req.name}=={version} is outside {req.specifier}")
    return problems


def test_lightning_excludes_the_malicious_releases_and_everything_below_the_fix():
    assert lightning_problems((REPO / "pyproject.toml").read_text()) == []


@pytest.mark.parametrize(
    "spec, problem",
    [
        ("lightning>=2.4", "allows 2.6.2"),
        ("lightning>=2.6.1,!=2.6.2,!=2.6.3", "allows 2.6.1"),
        ("lightning>=2.6.6,!=2.6.3", "lacks !=2.6.2"),
        ("lightning>=2.7", "refuses 2.6.6"),
    ],
)
def test_a_weaker_lightning_requirement_is_caught(spec, problem):
    pyproject = (REPO / "pyproject.toml").read_text()
    (line,) = [ln for ln in pyproject.splitlines() if ln.strip().startswith('"lightning')]
    injected = pyproject.replace(line, f'    "{spec}",')
    assert any(problem in p for p in lightning_problems(injected)), lightning_problems(injected)


def test_the_lock_pins_every_dependency_and_extra_within_its_bounds():
    assert lock_problems((REPO / "pyproject.toml").read_text(), LOCK.read_text()) == []
    lightning = next(r for r in _requirements((REPO / "pyproject.toml").read_text()) if r.name == "lightning")
    assert lightning.specifier.contains(_pins(LOCK.read_text())["lightning"])


def test_a_lock_missing_a_package_or_pinning_a_bad_lightning_is_caught():
    pyproject, lock = (REPO / "pyproject.toml").read_text(), LOCK.read_text()
    no_timm = "\n".join(ln for ln in lock.splitlines() if not ln.startswith("timm=="))
    assert lock_problems(pyproject, no_timm) == ["timm is not pinned"]
    bad = re.sub(r"(?m)^lightning==.*$", "lightning==2.6.3", lock)
    assert lock_problems(pyproject, bad) == ["lightning==2.6.3 is outside !=2.6.2,!=2.6.3,>=2.6.6"]


def test_the_lock_is_uv_output_for_every_extra_around_the_torch_make_install_pins():
    header = LOCK.read_text().splitlines()[:2]
    assert header[0] == "# This file was autogenerated by uv via the following command:"
    assert "uv pip compile pyproject.toml --all-extras -c requirements/torch.txt" in header[1]
    assert "--python-version 3.11" in header[1] and "-o requirements/constraints.txt" in header[1]
    torch_txt = [
        ln for ln in (REPO / "requirements" / "torch.txt").read_text().splitlines() if ln and ln[0] != "#"
    ]
    (makefile_pin,) = re.findall(r"(?m)^TORCH_PIN := (.*)$", (REPO / "Makefile").read_text())
    assert makefile_pin.split() == torch_txt == ["torch==2.14.1", "torchvision==0.29.1"]
    pins = _pins(LOCK.read_text())
    assert (pins["torch"], pins["torchvision"]) == ("2.14.1", "0.29.1")


@pytest.mark.slow
def test_the_built_wheel_trains_a_smoke_run_outside_the_checkout(tmp_path: Path) -> None:
    """`pip wheel .`, installed into a folder of its own, runs `python -m bev360.train debug=smoke` from a working
    directory outside the checkout: the config tree, the templates and the study specs ship inside it."""
    import os
    import subprocess
    import zipfile

    wheels = tmp_path / "wheels"
    build = [
        sys.executable,
        "-m",
        "pip",
        "wheel",
        "--no-deps",
        "--no-build-isolation",
        "-q",
        "-w",
        str(wheels),
    ]
    proc = subprocess.run([*build, str(REPO)], capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (wheel,) = wheels.glob("bev360-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for shipped in (
        "bev360/conf/train.yaml",
        "bev360/conf/debug/smoke.yaml",
        "bev360/conf/hparams_search/gamma_optuna.yaml",
        "bev360/sweeps/gamma_grid.yaml",
        "bev360/report/templates/page.html.j2",
        "bev360/py.typed",
    ):
        assert shipped in names, f"{shipped} is not in {wheel.name}"
    assert any(n.startswith("bev360/models/templates/") for n in names)
    site = tmp_path / "site"
    install = [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(site), str(wheel)]
    proc = subprocess.run(install, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    work = tmp_path / "work"  # outside the checkout: nothing is read from the repository's conf/
    work.mkdir()
    # the wheel's copy first on the path, ahead of the checkout's editable install; the dependencies from .venv
    env = {**os.environ, "PYTHONPATH": str(site), "WANDB_MODE": "disabled"}

    def run(*argv: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, *argv], capture_output=True, text=True, timeout=600, cwd=work, env=env
        )

    where = run("-c", "import bev360, bev360.runs as r; print(bev360.__file__); print(r.CONFIG_DIR)")
    assert where.returncode == 0, where.stderr[-3000:]
    module_file, config_dir = where.stdout.split()
    assert Path(module_file).is_relative_to(site) and Path(config_dir).is_relative_to(site)
    data, logs = tmp_path / "data", tmp_path / "logs"
    synth = run(
        "-m", "bev360.data", "synth", "--out", str(data), "--frames", "8", "--height", "64", "--quiet"
    )
    assert synth.returncode == 0, synth.stderr[-3000:]
    trained = run("-m", "bev360.train", "debug=smoke", f"data.root={data}", f"paths.log_dir={logs}")
    assert trained.returncode == 0, trained.stderr[-3000:]
    (record,) = logs.rglob("metrics.json")
    assert record.is_file() and '"iou_100"' in record.read_text()
    assert not list(work.iterdir())  # the run wrote under paths.log_dir, nothing into the working directory
