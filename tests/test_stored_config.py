"""Stored configs are data all the way down: every reader of a checkpoint's run config refuses an interpolation,
a file of a newer bev360, and says which older bev360 wrote a config it can no longer build
(``bev360.registry.check_stored_config``)."""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
from collections import OrderedDict
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import torch
from hydra.core.global_hydra import GlobalHydra
from hydra.utils import instantiate

from bev360.lit_module import CONFIG_KEY
from bev360.record import SCHEMA_VERSION
from bev360.registry import (
    SCHEMA_KEY,
    VERSION_KEY,
    StoredConfigError,
    StoredConfigTypeError,
    bev360_version,
)
from bev360.runs import find_last_checkpoint
from helpers.config import compose_config

Consumer = Callable[[Path], Any]


def payload(marker: Path) -> str:
    """An ordinary value whose interpolation, resolved when the config is built, opens (creates) ``marker``."""
    return f"${{oc.create:{{_target_: builtins.open, _args_: ['{marker}', w]}}}}"


def craft(source: Path, out: Path, edit: Callable[[dict[str, Any]], None]) -> Path:
    """A copy of the checkpoint ``source`` with ``edit`` applied to it (the whole checkpoint dict)."""
    checkpoint = torch.load(source, map_location="cpu", weights_only=True)
    edit(checkpoint)
    torch.save(checkpoint, out)
    return out


def plant(marker: Path) -> Callable[[dict[str, Any]], None]:
    """Put the payload in the grid's rows, at both places a consumer builds a grid from."""

    def edit(checkpoint: dict[str, Any]) -> None:
        checkpoint[CONFIG_KEY]["grid"]["rows"] = payload(marker)
        checkpoint[CONFIG_KEY]["model"]["grid"]["rows"] = payload(marker)

    return edit


def older_release(version: str | None) -> Callable[[dict[str, Any]], None]:
    """A checkpoint of an older bev360 (``version``; None: one before versions were recorded) whose dense sampler
    took an argument this bev360 no longer has."""

    def edit(checkpoint: dict[str, Any]) -> None:
        checkpoint.pop(VERSION_KEY, None)
        checkpoint.pop(SCHEMA_KEY, None)
        if version is not None:
            checkpoint[VERSION_KEY] = version
        checkpoint[CONFIG_KEY]["model"]["sampler"]["foo"] = 3

    return edit


@pytest.fixture(scope="module")
def trained_ckpt(trained_run: dict[str, Any]) -> Path:
    path = Path(trained_run["output_dir"]) / "checkpoints" / "last.ckpt"
    assert path.is_file()
    return path


@pytest.fixture(scope="module")
def crafted(trained_ckpt: Path, tmp_path_factory: pytest.TempPathFactory) -> Callable[..., Path]:
    """crafted(name, edit) → ``craft`` of the trained checkpoint, written once per module for each name: the
    checkpoint is large, and every consumer only reads it (each test keeps its own outputs in its tmp_path)."""
    root = tmp_path_factory.mktemp("crafted")
    written: dict[str, Path] = {}

    def get(name: str, edit: Callable[[dict[str, Any]], None]) -> Path:
        if name not in written:
            written[name] = craft(trained_ckpt, root / name, edit)
        return written[name]

    return get


@pytest.fixture(scope="module")
def planted(crafted: Callable[..., Path], tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(checkpoint, marker): the trained checkpoint with ``plant``'s payload, and the file the payload would
    create (a folder of its own, which no test creates on purpose)."""
    marker = tmp_path_factory.mktemp("planted") / "pwned"
    return crafted("crafted.ckpt", plant(marker)), marker


@pytest.fixture(scope="module")
def frame(tiny_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One stored frame of the tiny set, as predict's input."""
    folder = tmp_path_factory.mktemp("frame")
    first = sorted((tiny_dataset / "image" / "data").glob("*.png"))[0]
    return Path(shutil.copy(first, folder / first.name))


@pytest.fixture
def consumers(tmp_path: Path, frame: Path) -> Iterator[dict[str, Consumer]]:
    """Each reader of a checkpoint's stored config, run on a checkpoint path as its command would."""
    from bev360.distill import load_teacher
    from bev360.eval import evaluate
    from bev360.export import export
    from bev360.geometry import BEVGrid
    from bev360.gpu_check import _load_run
    from bev360.inference import load_model
    from bev360.predict import predict

    def run(name: str, overrides: list[str]) -> Any:
        try:
            cfg = compose_config(name, overrides)
        finally:
            GlobalHydra.instance().clear()
        return {"eval": evaluate, "predict": predict, "export": export}[name](cfg)

    logs = [f"paths.output_dir={tmp_path / 'eval'}", f"paths.log_dir={tmp_path / 'logs'}", "logger=none"]
    grid = BEVGrid(rows=40, cols=40, resolution=2.5)  # the tiny runs' grid (the teacher is refused before it)
    yield {
        "eval": lambda p: run("eval", [f"ckpt_path={p}", *logs]),
        "predict": lambda p: run(
            "predict", [f"ckpt_path={p}", f"input={frame}", f"out={tmp_path / 'out'}", "progress=false"]
        ),
        "export": lambda p: run("export", [f"ckpt_path={p}", "format=onnx", f"out={tmp_path / 'out.onnx'}"]),
        "load_model": load_model,
        "teacher": lambda p: load_teacher(p, grid),
        "gpu_check": _load_run,
    }
    GlobalHydra.instance().clear()


CONSUMERS = ["eval", "predict", "export", "load_model", "teacher", "gpu_check"]


def test_the_payload_is_live_when_the_check_is_skipped(
    trained_ckpt: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The injected value is a real attack: with the stored-config check taken out, loading the checkpoint
    resolves it and creates the marker. The refusals below are what stops it."""
    from bev360 import registry
    from bev360.inference import load_model

    marker = tmp_path / "pwned"
    crafted = craft(trained_ckpt, tmp_path / "crafted.ckpt", plant(marker))
    monkeypatch.setattr(registry, "check_stored_config", lambda config, **_: config)
    with contextlib.suppress(Exception):  # BEVGrid then gets a file object as its rows
        load_model(crafted)
    assert marker.exists()


def test_checkpoints_record_the_bev360_version_and_record_schema(trained_ckpt: Path) -> None:
    checkpoint = torch.load(trained_ckpt, map_location="cpu", weights_only=True)
    assert checkpoint[VERSION_KEY] == bev360_version()
    assert checkpoint[SCHEMA_KEY] == SCHEMA_VERSION


@pytest.mark.parametrize("consumer", CONSUMERS)
def test_an_interpolation_in_a_stored_config_is_refused_and_never_resolved(
    consumer: str, consumers: dict[str, Consumer], planted: tuple[Path, Path], tmp_path: Path
) -> None:
    crafted, marker = planted
    assert not marker.exists()
    with pytest.raises(
        StoredConfigError, match=r"`(model\.)?grid\.rows` holds an OmegaConf interpolation"
    ) as err:
        consumers[consumer](crafted)
    assert str(crafted) in str(err.value) and "\n" not in str(err.value)
    assert not marker.exists()
    assert not (tmp_path / "out").exists() and not (tmp_path / "out.onnx").exists()
    assert not (tmp_path / "eval" / "metrics.json").exists()


@pytest.mark.parametrize("consumer", CONSUMERS)
@pytest.mark.parametrize(
    ("key", "value", "shown"),
    [(VERSION_KEY, "99.0.0", "99.0.0"), (SCHEMA_KEY, SCHEMA_VERSION + 1, str(SCHEMA_VERSION + 1))],
    ids=["release", "record-schema"],
)
def test_a_checkpoint_of_a_newer_bev360_is_refused_naming_file_key_and_version(
    consumer: str, consumers: dict[str, Consumer], crafted: Callable[..., Path], key: str, value, shown
) -> None:
    newer = crafted(f"newer-{key}.ckpt", lambda c: c.update({key: value}))
    with pytest.raises(StoredConfigError, match=rf"`{key}` is {shown}: written .*newer") as err:
        consumers[consumer](newer)
    assert str(newer) in str(err.value) and "upgrade bev360" in str(err.value)


def test_a_newer_patch_release_still_loads(trained_ckpt: Path, tmp_path: Path) -> None:
    """Only a newer major.minor is refused: a later patch of this release reads the same configs."""
    from bev360.inference import load_model

    major, minor = bev360_version().split(".")[:2]
    patched = craft(
        trained_ckpt, tmp_path / "patch.ckpt", lambda c: c.update({VERSION_KEY: f"{major}.{minor}.99"})
    )
    assert load_model(patched).net is not None


def test_a_malformed_version_is_refused(trained_ckpt: Path, tmp_path: Path) -> None:
    from bev360.inference import load_model

    crafted = craft(trained_ckpt, tmp_path / "odd.ckpt", lambda c: c.update({VERSION_KEY: ["latest"]}))
    with pytest.raises(
        StoredConfigError, match=rf"`{VERSION_KEY}` is <list> \['latest'\], not a bev360 release"
    ):
        load_model(crafted)


@pytest.mark.parametrize("consumer", CONSUMERS)
@pytest.mark.parametrize("version", [None, "0.0.1"], ids=["unversioned", "older"])
def test_an_older_release_with_a_removed_sampler_argument_is_one_line_naming_file_and_key(
    consumer: str, consumers: dict[str, Consumer], crafted: Callable[..., Path], version: str | None
) -> None:
    old = crafted(f"old-{version}.ckpt", older_release(version))
    with pytest.raises(StoredConfigTypeError, match=r"model\.sampler\.foo: not a parameter of") as err:
        consumers[consumer](old)
    message = str(err.value)
    assert str(old) in message and "\n" not in message
    written = (
        f"no `{VERSION_KEY}`, so an older bev360 wrote it"
        if version is None
        else f"bev360 {version} wrote it"
    )
    assert written in message


def test_an_older_teacher_with_a_removed_argument_names_file_and_key(
    consumers: dict[str, Consumer], trained_ckpt: Path, tmp_path: Path
) -> None:
    """The teacher builds the stored grid too: an argument a later BEVGrid dropped is named, with the file."""

    def edit(checkpoint: dict[str, Any]) -> None:
        checkpoint.pop(VERSION_KEY, None)
        checkpoint[CONFIG_KEY]["grid"]["foo"] = 1

    old = craft(trained_ckpt, tmp_path / "old_teacher.ckpt", edit)
    with pytest.raises(
        StoredConfigTypeError, match=r"grid\.foo: not a parameter of bev360\.geometry\.BEVGrid"
    ) as err:
        consumers["teacher"](old)
    assert str(old) in str(err.value) and "older bev360" in str(err.value)


# ---------------------------------------------------------------------------------------------- resume
def write_run(logs: Path, run: str, mtime: float, **extra: Any) -> Path:
    """A run's last.ckpt with Lightning's two resume keys and ``extra`` entries, modified at ``mtime``."""
    path = logs / "train" / "runs" / run / "checkpoints" / "last.ckpt"
    path.parent.mkdir(parents=True)
    torch.save({"state_dict": OrderedDict(w=torch.zeros(2)), "global_step": 3, **extra}, path)
    os.utime(path, (mtime, mtime))
    return path


@pytest.mark.parametrize(
    ("extra", "named"),
    [
        (
            {CONFIG_KEY: {"model": {"loss": {"gamma": "${oc.create:{_target_: builtins.exec}}"}}}},
            "model.loss.gamma",
        ),
        ({CONFIG_KEY: {"model": {}}, VERSION_KEY: "99.0.0"}, f"`{VERSION_KEY}` is 99.0.0"),
        ({CONFIG_KEY: {"model": {"_target_": "builtins.exec"}}}, "model._target_ = 'builtins.exec'"),
    ],
    ids=["interpolation", "newer", "unregistered"],
)
def test_resume_lookup_skips_a_checkpoint_whose_stored_config_is_refused(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, extra: dict[str, Any], named: str
) -> None:
    logs = tmp_path / "logs"
    older = write_run(logs, "older", mtime=1_000_000, **{CONFIG_KEY: {"model": {"loss": {"gamma": 2.0}}}})
    newer = write_run(logs, "newer", mtime=2_000_000, **extra)
    with caplog.at_level(logging.WARNING):
        assert find_last_checkpoint(logs, "train") == older
    assert any(str(newer) in r.getMessage() and named in r.getMessage() for r in caplog.records)


def test_a_resumed_module_refuses_a_stored_interpolation_and_keeps_its_own_config(
    compose_fast, tmp_path: Path
) -> None:
    """``trainer.fit(ckpt_path=...)`` restores through ``on_load_checkpoint``: a refused stored config is never
    taken over, so the resumed run's checkpoints could not carry it on."""
    model = instantiate(compose_fast([]).model)
    own = {"model": {"loss": {"gamma": 2.0}}}
    model.run_config = own
    checkpoint = {CONFIG_KEY: {"model": {"loss": {"gamma": payload(tmp_path / "pwned")}}}}
    with pytest.raises(StoredConfigError, match=r"`model\.loss\.gamma` holds an OmegaConf interpolation"):
        model.on_load_checkpoint(checkpoint)
    assert model.run_config is own and not (tmp_path / "pwned").exists()
    model.on_load_checkpoint({CONFIG_KEY: {"model": {"loss": {"gamma": 5.0}}}})
    assert model.run_config == {"model": {"loss": {"gamma": 5.0}}}
