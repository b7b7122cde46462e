"""bev360.registry: only registered ``_target_``\\s are built, from checkpoints and composed configs alike."""

from __future__ import annotations

import textwrap
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import lightning as L
import pytest
import torch
from hydra.core.global_hydra import GlobalHydra
from hydra.utils import instantiate
from omegaconf import OmegaConf, open_dict

from bev360 import registry
from bev360.config import CONFIG_DIR, ConfigTypeError
from bev360.lit_module import CONFIG_KEY
from bev360.registry import SCHEMA_KEY, VERSION_KEY, UnregisteredTargetError, check_targets
from helpers.ci import marker_node
from helpers.config import TRAINED_RUN_OVERRIDES, compose_config


@pytest.fixture
def clean_registry(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """A registry that forgets, after the test, what the test registered (and re-reads entry points)."""
    monkeypatch.setattr(registry, "_registered", set())
    monkeypatch.setattr(registry, "_builtins_loaded", False)
    yield


class CountingCallback(L.Callback):
    """A user callback for the register() tests: counts its instances."""

    instances = 0

    def __init__(self) -> None:
        CountingCallback.instances += 1


def _conf_targets() -> set[str]:
    found: set[str] = set()
    for path in CONFIG_DIR.rglob("*.yaml"):
        node = OmegaConf.to_container(OmegaConf.load(path), resolve=False)
        found |= {str(n["_target_"]) for _, n in registry.walk_targets(node)}
    return found


def test_every_target_of_the_conf_tree_is_registered_and_resolves() -> None:
    targets = _conf_targets()
    assert {"bev360.lit_module.BEVLitModule", "torch.optim.AdamW", "optuna.samplers.TPESampler"} <= targets
    unregistered = sorted(t for t in targets if not registry.is_registered(t))
    assert unregistered == [], f"add these to bev360.registry: {unregistered}"
    for target in targets:
        assert callable(registry.resolve(target))


@pytest.mark.parametrize("target", ["builtins.open", "os.system", "subprocess.run", "${oc.env:EVIL}"])
def test_check_targets_refuses_and_names_each_key(target: str) -> None:
    cfg = {
        "model": {
            "_target_": "bev360.lit_module.BEVLitModule",
            "loss": {"_target_": target},
            "ranges_m": [100, {"extra": [{"_target_": target}]}],
        }
    }
    with pytest.raises(UnregisteredTargetError, match="2 `_target_` not registered") as err:
        check_targets(OmegaConf.create(cfg) if "$" not in target else cfg, source="checkpoint x.ckpt")
    msg = str(err.value)
    assert msg.startswith("checkpoint x.ckpt: 2 `_target_` not registered")
    assert f"model.loss._target_ = {target!r}" in msg
    assert f"model.ranges_m[1].extra[0]._target_ = {target!r}" in msg
    assert "bev360.registry.register(" in msg and "bev360.lit_module" not in msg


def test_check_targets_refuses_in_one_line() -> None:
    cfg = {"a": {"_target_": "os.system"}, "b": [{"_target_": "builtins.exec"}]}
    with pytest.raises(UnregisteredTargetError, match="2 `_target_` not registered") as err:
        check_targets(cfg, source="x.json")
    assert "\n" not in str(err.value)
    assert "a._target_ = 'os.system'; b[0]._target_ = 'builtins.exec'" in str(err.value)


def test_errors_of_files_are_user_errors_keeping_their_old_bases() -> None:
    from bev360.errors import UserError
    from bev360.models.hub import PretrainedFormatError
    from bev360.runs import CheckpointReadError

    for cls, old in (
        (UnregisteredTargetError, ValueError),
        (PretrainedFormatError, ValueError),
        (CheckpointReadError, RuntimeError),
        (registry.StoredConfigError, ValueError),
        (registry.StoredConfigShapeError, TypeError),
        (registry.StoredConfigTypeError, ConfigTypeError),
    ):
        assert issubclass(cls, UserError) and issubclass(cls, old), cls


def _stored(**model: Any) -> dict[str, Any]:
    return {"model": {"_target_": "bev360.losses.BEVLoss", **model}, "seed": 0}


@pytest.mark.parametrize(
    ("config", "match"),
    [
        (_stored(gamma="${oc.env:HOME}"), r"x\.ckpt \(stored config `cfg`\): `model\.gamma` holds an OmegaConf"),
        (_stored(gamma="\\${escaped}"), r"`model\.gamma` holds an OmegaConf interpolation"),
        ({"a": [1, {"b": ["ok", "${x}"]}]}, r"`a\[1\]\.b\[1\]` holds an OmegaConf interpolation"),
        ({"a": torch.zeros(1)}, r"`a` holds a Tensor, not config data"),
        ({"a": {3.5: 1}}, r"`a` has a key of type float"),
        ({VERSION_KEY: "99.0.0"}, rf"x\.ckpt: `{VERSION_KEY}` is 99\.0\.0: written by a newer bev360"),
        ({VERSION_KEY: "next"}, rf"`{VERSION_KEY}` is 'next', not a bev360 release"),
        ({SCHEMA_KEY: True}, rf"`{SCHEMA_KEY}` is <bool> True, not a run-record schema version"),
        ({SCHEMA_KEY: -1}, rf"`{SCHEMA_KEY}` is <int> -1, not a run-record schema version"),
    ],
    ids=["interpolation", "escaped", "in-a-list", "tensor", "float-key", "newer", "not-a-version", "bool-schema",
         "negative-schema"],
)  # fmt: skip
def test_check_stored_config_refuses_what_is_not_plain_data_of_this_bev360(config: Any, match: str) -> None:
    with pytest.raises(registry.StoredConfigError, match=match) as err:
        registry.check_stored_config(config, file="x.ckpt", key="cfg")
    assert "\n" not in str(err.value)


def test_check_stored_config_refuses_a_non_mapping_and_absurd_nesting() -> None:
    with pytest.raises(
        registry.StoredConfigShapeError, match="x.ckpt: `cfg` is a list, not the config mapping"
    ):
        registry.check_stored_config([{"_target_": "os.system"}], file="x.ckpt", key="cfg")
    deep: dict[str, Any] = {}
    node = deep
    for _ in range(registry.MAX_STORED_DEPTH + 1):
        node["a"] = {}
        node = node["a"]
    with pytest.raises(registry.StoredConfigError, match="nested deeper than"):
        registry.check_stored_config(deep, file="x.json")


def test_check_stored_config_passes_plain_data_and_types_only_what_is_built() -> None:
    config = {**_stored(gamma=2.0), "grid": {"_target_": "bev360.geometry.BEVGrid", "foo": 1}}
    config["tags"] = ["a", 1, None, True, {"b": 2.5, 3: "int keys are data too"}]
    assert registry.check_stored_config(config, file="x.ckpt", build=("model",)) is config
    with pytest.raises(registry.StoredConfigTypeError, match=r"x\.ckpt: .*grid\.foo: not a parameter of"):
        registry.check_stored_config(config, file="x.ckpt")
    config["model"]["gamma"] = "two"
    with pytest.raises(registry.StoredConfigTypeError, match=r"model\.gamma: expected float, got str 'two'"):
        registry.check_stored_config(config, file="x.ckpt", build=("model",))
    with pytest.raises(UnregisteredTargetError, match=r"model\._target_ = 'os\.system'"):
        registry.check_stored_config({"model": {"_target_": "os.system"}}, file="x.ckpt", build=())


def test_resolve_refuses_an_unregistered_target_without_importing_it() -> None:
    with pytest.raises(UnregisteredTargetError, match="`no_such_pkg.boom` is not a registered target"):
        registry.resolve("no_such_pkg.boom")


def test_a_registered_user_target_passes(clean_registry: None, compose_fast) -> None:
    from bev360.train import train

    target = f"{__name__}.CountingCallback"
    cfg = compose_fast(["train=false", "test=false", "logger=none"])
    with open_dict(cfg):
        cfg.callbacks.counting = {"_target_": target}
    with pytest.raises(UnregisteredTargetError, match=rf"callbacks\.counting\._target_ = '{target}'"):
        train(cfg)
    assert CountingCallback.instances == 0
    assert registry.register(target) == target
    _, objects = train(cfg)
    assert CountingCallback.instances == 1
    assert any(isinstance(c, CountingCallback) for c in objects["callbacks"])
    registry.unregister(target)
    assert not registry.is_registered(target)


def test_register_takes_the_object_and_refuses_junk(clean_registry: None) -> None:
    assert registry.register(CountingCallback) == f"{__name__}.CountingCallback"
    assert registry.is_registered(CountingCallback)
    with pytest.raises(ValueError, match="dotted path"):
        registry.register("not a path")
    with pytest.raises(TypeError, match="dotted path or a class or function"):
        registry.register(3)  # type: ignore[arg-type]  # the wrong type is the point
    with pytest.raises(ValueError, match="built-in"):
        registry.unregister("torch.optim.AdamW")


def test_an_entry_point_registers_a_user_target(
    clean_registry: None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A real installed distribution (a .dist-info on sys.path) declaring the `bev360.registry` group."""
    (tmp_path / "userpkg_targets.py").write_text(
        textwrap.dedent(
            """
            def make_thing(size: int = 1) -> dict:
                return {"size": size}
            """
        )
    )
    info = tmp_path / "userpkg-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: userpkg\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[bev360.registry]\nthing = userpkg_targets:make_thing\n")
    assert not registry.is_registered("userpkg_targets.make_thing")  # not installed yet
    monkeypatch.setattr(registry, "_builtins_loaded", False)
    monkeypatch.syspath_prepend(str(tmp_path))
    check_targets({"thing": {"_target_": "userpkg_targets.make_thing", "size": 2}}, source="test")
    assert registry.resolve("userpkg_targets.make_thing")(size=2) == {"size": 2}


def test_a_broken_entry_point_is_named(clean_registry: None, tmp_path: Path, monkeypatch) -> None:
    info = tmp_path / "brokenpkg-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: brokenpkg\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[bev360.registry]\nbroken = no_such_module_xyz:Thing\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ImportError, match="entry point 'broken' = 'no_such_module_xyz:Thing'"):
        registry.registered()


def test_an_unknown_target_in_a_composed_config_is_refused_before_any_work(
    compose_fast, tmp_path: Path
) -> None:
    from bev360.train import train

    marker = tmp_path / "called"
    cfg = compose_fast(["logger=csv"])
    with open_dict(cfg):
        cfg.callbacks.evil = marker_node("builtins.open", marker)
    # the node is live: built, it would create the marker
    instantiate(OmegaConf.create(marker_node("builtins.open", tmp_path / "control")))
    assert (tmp_path / "control").exists()
    with pytest.raises(UnregisteredTargetError, match=r"callbacks\.evil\._target_ = 'builtins.open'"):
        train(cfg)
    assert not marker.exists()
    assert not (tmp_path / "run" / "csv").exists() and not (tmp_path / "run" / "checkpoints").exists()


def test_resume_refuses_a_crafted_checkpoint_config_and_builds_nothing_of_it(
    trained_run, tiny_dataset: Path, tmp_path: Path
) -> None:
    """``ckpt_path=`` in train restores state dicts only, and refuses a crafted stored config before the restored
    run could carry it into its own checkpoints: nothing in it is built, nothing is trained or written."""
    from bev360.train import train

    ckpt = torch.load(trained_run["summary"]["checkpoint"], map_location="cpu", weights_only=True)
    markers = {
        t: tmp_path / f"called_{t.replace('.', '_')}"
        for t in ("builtins.open", "os.system", "subprocess.run")
    }
    stored = ckpt[CONFIG_KEY]
    stored["model"]["loss"] = marker_node("builtins.open", markers["builtins.open"])
    stored["data"] = marker_node("os.system", markers["os.system"])
    stored["model"]["ranges_m"] = [marker_node("subprocess.run", markers["subprocess.run"])]
    ckpt["hyper_parameters"] = {
        **ckpt.get("hyper_parameters", {}),
        "evil": marker_node("os.system", markers["os.system"]),
    }
    crafted = tmp_path / "crafted.ckpt"
    torch.save(ckpt, crafted)

    overrides = [*TRAINED_RUN_OVERRIDES, f"ckpt_path={crafted}", "test=false"]
    try:
        cfg = compose_config("train", overrides, tiny_dataset, tmp_path / "run", tmp_path / "logs")
        with pytest.raises(
            UnregisteredTargetError, match=r"crafted\.ckpt.*3 `_target_`.*model\.loss\._target_"
        ):
            train(cfg)
    finally:
        GlobalHydra.instance().clear()
    assert not any(m.exists() for m in markers.values())
    assert not list((tmp_path / "run").rglob("*.ckpt"))
