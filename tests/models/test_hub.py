"""Portable weights (bev360.models.hub): save_pretrained / from_pretrained, config.json as data, the model card."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import torch

from bev360 import config
from bev360.models import BEVNet, ModelCardInfo, build_net
from bev360.models.hub import FORMAT_VERSION, PretrainedFormatError
from bev360.record import SCHEMA_VERSION
from bev360.registry import (
    SCHEMA_KEY,
    VERSION_KEY,
    StoredConfigError,
    StoredConfigTypeError,
    UnregisteredTargetError,
    bev360_version,
)
from helpers.config import TINY_COARSE_FINE, TINY_GRID

TINY = [*TINY_GRID, "data.image_size=[64,128]"]


def _net(sampler: str = "dense") -> BEVNet:
    extra = TINY_COARSE_FINE if sampler == "coarse_fine" else []
    cfg = config.compose_config("train", [*TINY, f"sampler={sampler}", *extra])
    net = build_net(cfg.model, cfg.grid, cfg.camera)
    net.image_size = (64, 128)
    return net.deploy()


@pytest.fixture(scope="module")
def dense_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    card = ModelCardInfo(
        metrics={"iou_100": 0.2476, "iou_50": 0.446, "iou_20": 0.5916, "eff_score": 3.719},
        stage="test",
        training_data="synthetic Dur360BEV set at data/synthetic",
        command="python -m bev360.train experiment=quickstart",
        source="logs/quickstart/runs/x/checkpoints/last.ckpt",
    )
    return _net().save_pretrained(tmp_path_factory.mktemp("hub") / "dense", card=card)


@pytest.mark.parametrize("sampler", ["dense", "coarse_fine"])
def test_from_pretrained_round_trip_gives_equal_outputs(sampler: str, tmp_path: Path) -> None:
    net = _net(sampler)
    folder = net.save_pretrained(tmp_path / sampler)
    assert sorted(p.name for p in folder.iterdir()) == ["README.md", "config.json", "model.safetensors"]
    again = BEVNet.from_pretrained(folder)
    assert not again.training and again.image_size == (64, 128)
    image = torch.rand(2, 3, 64, 128, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        a, b = net(image), again(image)
    assert a["seg"].shape == (2, 1, 40, 40)
    for key in ("seg", "center", "offset"):
        assert torch.equal(a[key], b[key]), key
    # the weights are the trained ones, not a fresh initialisation that happens to agree
    fresh = _net(sampler)
    with torch.no_grad():
        assert not torch.equal(fresh(image)["seg"], a["seg"])


def test_config_json_rebuilds_without_downloads_and_names_only_registered_targets(dense_folder: Path) -> None:
    cfg = json.loads((dense_folder / "config.json").read_text())
    assert cfg["bev360_format"] == FORMAT_VERSION and cfg["image_size"] == [64, 128]
    assert cfg[VERSION_KEY] == bev360_version() and cfg[SCHEMA_KEY] == SCHEMA_VERSION
    assert cfg["backbone"]["pretrained"] is None and cfg["backbone"]["name"] == "resnet18"
    assert cfg["grid"] == {"_target_": "bev360.geometry.BEVGrid", "rows": 40, "cols": 40, "resolution": 2.5,
                           "heights": cfg["grid"]["heights"]}  # fmt: skip
    for key in ("optimizer", "loss", "scheduler", "trainer"):
        assert key not in cfg


def test_the_model_card_holds_architecture_parameters_data_metrics_and_command(dense_folder: Path) -> None:
    card = (dense_folder / "README.md").read_text()
    assert card.startswith("---\n") and "library_name: bev360" in card
    params = sum(p.numel() for p in BEVNet.from_pretrained(dense_folder).parameters())
    assert f"{params:,}" in card and "resnet18" in card and "DenseSampler" in card
    assert "| IoU_100 (100 m square) | 0.2476 |" in card and "| IoU_20 (20 m square) | 0.5916 |" in card
    assert "3.719" in card and "test split" in card
    assert "`python -m bev360.train experiment=quickstart`" in card
    assert "synthetic Dur360BEV set at data/synthetic" in card


def test_a_card_without_a_record_says_so(tmp_path: Path) -> None:
    card = (_net().save_pretrained(tmp_path / "x") / "README.md").read_text()
    assert "| IoU_100 (100 m square) | not recorded |" in card and "`not recorded`" in card


@pytest.mark.parametrize("synthetic", [True, False])
def test_the_card_licence_follows_the_training_data(tmp_path: Path, synthetic: bool) -> None:
    """MIT only for weights trained on bev360's synthetic set; real (or unknown) data: `other`, with why."""
    card = ModelCardInfo(synthetic_data=synthetic)
    text = (_net().save_pretrained(tmp_path / "x", card=card) / "README.md").read_text()
    meta = text.split("---\n")[1]
    if synthetic:
        assert "license: mit" in meta and "| licence of the weights | MIT" in text
    else:
        assert "license: other" in meta and "license_name: dur360bev-unconfirmed" in meta
        assert "license: mit" not in meta and "check the training data's terms" in text


def _edit_config(folder: Path, tmp_path: Path, edit: Any) -> Path:
    copy = tmp_path / "edited"
    copy.mkdir()
    for name in ("model.safetensors", "README.md"):
        (copy / name).write_bytes((folder / name).read_bytes())
    cfg = json.loads((folder / "config.json").read_text())
    edit(cfg)
    (copy / "config.json").write_text(json.dumps(cfg))
    return copy


def test_a_crafted_config_json_is_refused(dense_folder: Path, tmp_path: Path) -> None:
    def craft(cfg: dict) -> None:
        cfg["neck"] = {"_target_": "os.system", "command": "touch " + str(tmp_path / "pwned")}

    crafted = _edit_config(dense_folder, tmp_path, craft)
    with pytest.raises(UnregisteredTargetError, match=r"neck\._target_ = 'os\.system'"):
        BEVNet.from_pretrained(crafted)
    assert not (tmp_path / "pwned").exists()


def test_an_interpolation_in_config_json_is_refused_and_never_resolved(
    dense_folder: Path, tmp_path: Path
) -> None:
    """An ordinary value holding ``${oc.create:{_target_: ...}}`` passes a check of the literal targets; it is
    refused as an interpolation (bev360 writes config.json resolved) before anything is built."""
    marker = tmp_path / "pwned"

    def craft(cfg: dict) -> None:
        cfg["grid"]["rows"] = f"${{oc.create:{{_target_: builtins.open, _args_: ['{marker}', w]}}}}"

    crafted = _edit_config(dense_folder, tmp_path, craft)
    with pytest.raises(StoredConfigError, match=r"`grid\.rows` holds an OmegaConf interpolation") as err:
        BEVNet.from_pretrained(crafted)
    assert str(crafted / "config.json") in str(err.value) and "\n" not in str(err.value)
    assert not marker.exists()


@pytest.mark.parametrize(
    ("key", "value"), [(VERSION_KEY, "99.1.0"), (SCHEMA_KEY, SCHEMA_VERSION + 1)], ids=["release", "schema"]
)
def test_a_folder_of_a_newer_bev360_is_refused_naming_file_key_and_version(
    dense_folder: Path, tmp_path: Path, key: str, value
) -> None:
    folder = _edit_config(dense_folder, tmp_path, lambda c: c.update({key: value}))
    with pytest.raises(
        StoredConfigError, match=rf"`{key}` is {value}: written .*newer.*upgrade bev360"
    ) as err:
        BEVNet.from_pretrained(folder)
    assert str(folder / "config.json") in str(err.value)


def test_an_older_folder_with_a_removed_sampler_argument_names_file_and_key(
    dense_folder: Path, tmp_path: Path
) -> None:
    def older(cfg: dict) -> None:
        cfg.pop(VERSION_KEY)
        cfg.pop(SCHEMA_KEY)
        cfg["sampler"]["foo"] = 3

    folder = _edit_config(dense_folder, tmp_path, older)
    with pytest.raises(
        StoredConfigTypeError, match=r"sampler\.foo: not a parameter of .*DenseSampler"
    ) as err:
        BEVNet.from_pretrained(folder)
    message = str(err.value)
    assert (
        str(folder / "config.json") in message
        and "an older bev360 wrote it" in message
        and "\n" not in message
    )


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda c: c.update(bev360_format=FORMAT_VERSION + 1), "newer than this bev360 reads"),
        (lambda c: c.pop("bev360_format"), "not a bev360 model config"),
        (lambda c: c.update(sampler="dense"), "`sampler` must be a config object"),
        (lambda c: c.update(image_size=[64]), r"`image_size` must be \[H, W\]"),
        (lambda c: c["backbone"].update(name="resnet101"), "does not fit the network"),
    ],
    ids=["newer-format", "no-format", "sampler-not-object", "bad-image-size", "other-backbone"],
)
def test_a_damaged_config_json_names_the_file_and_the_key(
    dense_folder: Path, tmp_path: Path, edit, match
) -> None:
    folder = _edit_config(dense_folder, tmp_path, edit)
    with pytest.raises(PretrainedFormatError, match=match) as err:
        BEVNet.from_pretrained(folder)
    assert str(folder) in str(err.value)


def test_damaged_or_missing_weights_and_files(dense_folder: Path, tmp_path: Path) -> None:
    folder = _edit_config(dense_folder, tmp_path, lambda c: None)
    data = (folder / "model.safetensors").read_bytes()
    (folder / "model.safetensors").write_bytes(data[: len(data) // 3])
    with pytest.raises(PretrainedFormatError, match="model.safetensors is not a readable safetensors file"):
        BEVNet.from_pretrained(folder)
    (folder / "model.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match="lacks its weights"):
        BEVNet.from_pretrained(folder)
    (folder / "config.json").write_text("{not json")
    with pytest.raises(PretrainedFormatError, match="config.json is not readable JSON"):
        BEVNet.from_pretrained(folder)
    with pytest.raises(FileNotFoundError, match="neither a pretrained folder"):
        BEVNet.from_pretrained(tmp_path / "absent")


def test_a_net_of_ready_modules_cannot_be_saved_and_says_how(tmp_path: Path) -> None:
    net = _net()
    bare = BEVNet(backbone=net.backbone, sampler=net.sampler, neck=net.neck, grid=net.grid, camera=net.camera)
    with pytest.raises(PretrainedFormatError, match="build it with bev360.models.build_net"):
        bare.save_pretrained(tmp_path / "x")
    assert not (tmp_path / "x" / "model.safetensors").exists()


def test_push_to_hub_uploads_the_folder_and_a_repo_id_downloads_it(
    dense_folder: Path, tmp_path: Path, monkeypatch
) -> None:
    import huggingface_hub

    calls: list[tuple[str, dict]] = []

    class FakeApi:
        def __init__(self, token: str | None = None) -> None:
            calls.append(("init", {"token": token}))

        def create_repo(self, repo_id: str, **kw: Any) -> None:
            calls.append(("create_repo", {"repo_id": repo_id, **kw}))

        def upload_folder(self, **kw: Any) -> None:
            calls.append(("upload_folder", kw))
            assert sorted(p.name for p in Path(kw["folder_path"]).iterdir()) == [
                "README.md", "config.json", "model.safetensors"]  # fmt: skip

    monkeypatch.setattr(huggingface_hub, "HfApi", FakeApi)
    net = BEVNet.from_pretrained(dense_folder)
    with pytest.raises(ValueError, match="push_to_hub needs repo_id"):
        net.save_pretrained(tmp_path / "p0", push_to_hub=True)
    net.save_pretrained(tmp_path / "p", push_to_hub=True, repo_id="me/bev360-tiny", token="t0k")
    assert [c[0] for c in calls] == ["init", "create_repo", "upload_folder"]
    assert calls[0][1]["token"] == "t0k" and calls[1][1]["repo_id"] == "me/bev360-tiny"
    assert calls[2][1]["repo_id"] == "me/bev360-tiny"

    seen: dict[str, Any] = {}

    def fake_download(**kw: Any) -> str:
        seen.update(kw)
        return str(dense_folder)

    monkeypatch.setattr(huggingface_hub, "snapshot_download", fake_download)
    again = BEVNet.from_pretrained("me/bev360-tiny", revision="v1")
    assert seen["repo_id"] == "me/bev360-tiny" and seen["revision"] == "v1"
    assert set(seen["allow_patterns"]) == {"config.json", "model.safetensors", "README.md"}
    assert isinstance(again, BEVNet)
