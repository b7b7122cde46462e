"""bev360.inference.load_model: a checkpoint or pretrained folder loaded as data, giving the trained network."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from bev360.data.dataset import collate_bev
from bev360.eval import evaluate
from bev360.inference import load_model
from bev360.lit_module import CONFIG_KEY
from bev360.models import BEVNet
from bev360.registry import UnregisteredTargetError


def _frames(tiny_dataset: Path, n: int = 2) -> torch.Tensor:
    from bev360.data.dataset import Dur360BEVDataset

    dataset = Dur360BEVDataset(tiny_dataset, split="val", image_size=(64, 128))
    return collate_bev([dataset[i] for i in range(n)])["image"]


def test_the_loaded_network_is_the_trained_one(trained_run, tiny_dataset: Path, tmp_path: Path) -> None:
    from helpers.config import compose_config

    ckpt = trained_run["summary"]["checkpoint"]
    loaded = load_model(ckpt)
    assert loaded.image_size == (64, 128) and loaded.grid.shape == (40, 40)
    assert not loaded.net.training and loaded.net.rand_flip is False
    # eval builds the whole lit module from the same checkpoint: the two networks agree on real frames
    cfg = compose_config("eval", [f"ckpt_path={ckpt}", f"paths.output_dir={tmp_path / 'e'}",
                                  f"paths.log_dir={tmp_path / 'l'}", "trainer.enable_progress_bar=false"])  # fmt: skip
    _, objects = evaluate(cfg)
    image = _frames(tiny_dataset)
    with torch.no_grad():
        ours = loaded.net(image)["seg"]
        theirs = objects["model"].eval()(image)["seg"]
    assert ours.shape == (2, 1, 40, 40)
    # atol 1e-4: eval's module runs channels_last (the lit module's default), load_model's net the default layout;
    # on an AVX2-only CPU the two summation orders differ by up to 1.1e-5 (a wrong network differs by tenths)
    assert torch.allclose(ours, theirs, atol=1e-4), float((ours - theirs).abs().max())
    # a network that predicts something: the equality is not 0 == 0
    assert 0 < int((ours > 0).sum()) < ours.numel()
    # what the run left beside the checkpoint: its record
    assert loaded.record is not None and loaded.record.iou_100 == trained_run["summary"]["iou_100"]
    info = loaded.card_info()
    assert info.metrics is not None and info.metrics["iou_100"] == loaded.record.iou_100
    assert info.source == str(ckpt)


def test_a_crafted_checkpoint_is_refused_before_anything_is_built(
    trained_run, tmp_path: Path, monkeypatch
) -> None:
    ckpt = torch.load(trained_run["summary"]["checkpoint"], map_location="cpu", weights_only=True)
    ckpt[CONFIG_KEY]["model"]["backbone"]["_target_"] = "builtins.open"
    ckpt[CONFIG_KEY]["model"]["backbone"]["file"] = str(tmp_path / "pwned")
    ckpt[CONFIG_KEY]["model"]["backbone"]["mode"] = "w"
    crafted = tmp_path / "crafted.ckpt"
    torch.save(ckpt, crafted)
    with pytest.raises(UnregisteredTargetError, match="builtins.open") as err:
        load_model(crafted)
    assert "model.backbone._target_ = 'builtins.open'" in str(err.value) and str(crafted) in str(err.value)
    assert not (tmp_path / "pwned").exists()


def test_missing_damaged_and_foreign_files_name_the_file(trained_run, tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="nope.ckpt not found"):
        load_model(tmp_path / "nope.ckpt")
    cut = tmp_path / "cut.ckpt"
    cut.write_bytes(Path(trained_run["summary"]["checkpoint"]).read_bytes()[:4096])
    with pytest.raises(RuntimeError, match=r"cut\.ckpt.*weights_only=True"):
        load_model(cut)
    ckpt = torch.load(trained_run["summary"]["checkpoint"], map_location="cpu", weights_only=True)
    bare = tmp_path / "bare.ckpt"
    torch.save({"state_dict": ckpt["state_dict"]}, bare)
    with pytest.raises(RuntimeError, match="carries no run config"):
        load_model(bare)
    ckpt[CONFIG_KEY]["model"]["backbone"]["name"] = "efficientnet_b0"
    other = tmp_path / "other.ckpt"
    torch.save(ckpt, other)
    with pytest.raises(RuntimeError, match=r"other\.ckpt: its weights do not fit"):
        load_model(other)


def test_the_training_command_comes_from_the_run_dir(trained_run, tmp_path: Path) -> None:
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / ".hydra").mkdir()
    (run / ".hydra" / "overrides.yaml").write_text(
        "- experiment=quickstart\n- model.loss.gamma=2.0\n- tags=[a b]\n"
    )
    ckpt = run / "checkpoints" / "last.ckpt"
    ckpt.write_bytes(Path(trained_run["summary"]["checkpoint"]).read_bytes())
    loaded = load_model(ckpt)
    assert (
        loaded.train_command
        == "python -m bev360.train experiment=quickstart model.loss.gamma=2.0 'tags=[a b]'"
    )
    assert loaded.record is None  # no metrics.json in this run dir
    assert loaded.card_info().metrics is None


def test_a_pretrained_folder_loads_like_the_checkpoint(
    trained_run, tiny_dataset: Path, tmp_path: Path
) -> None:
    loaded = load_model(trained_run["summary"]["checkpoint"])
    folder = loaded.net.save_pretrained(tmp_path / "hf", card=loaded.card_info())
    again = load_model(folder)
    assert isinstance(again.net, BEVNet) and again.image_size == (64, 128) and again.source == str(folder)
    image = _frames(tiny_dataset)
    with torch.no_grad():
        assert torch.equal(loaded.net(image)["seg"], again.net(image)["seg"])
