"""Backbones: truncation, channel widths, normalisation, EfficientNet settings, local weight loading."""

from __future__ import annotations

import pytest
import timm
import torch
from timm.layers import DropPath

from bev360.models.backbones import BACKBONES, DUR360BEV_MEAN, DUR360BEV_STD, Backbone, resolve_normalize


@pytest.mark.parametrize("name", sorted(BACKBONES))
def test_feature_shapes_and_channels(name: str) -> None:
    torch.manual_seed(0)
    bb = Backbone(name).eval()
    x = torch.rand(2, 3, 32, 64)
    with torch.no_grad():
        f8, f16 = bb(x)
    c8, c16 = BACKBONES[name].channels
    assert bb.channels == (c8, c16)
    assert bb.strides == (8, 16)
    assert f8.shape == (2, c8, 4, 8)
    assert f16.shape == (2, c16, 2, 4)


def test_parameter_counts_match_reference_truncation() -> None:
    # docs/reference.md#dense-parameter-counts and #coarse-fine-parameter-counts: ResNet-101 stem..layer3 and
    # EfficientNet-b4 stem + blocks 0–21.
    count = {n: sum(p.numel() for p in Backbone(n).parameters()) for n in ("resnet101", "efficientnet_b4")}
    assert count["resnet101"] == 27_535_424
    assert count["efficientnet_b4"] == 3_635_984


@pytest.mark.parametrize("name", ["efficientnet_b4", "efficientnet_b0"])
def test_efficientnet_keeps_nothing_after_stride16(name: str) -> None:
    bb = Backbone(name)
    assert len(bb.body.blocks) == 5
    assert not hasattr(bb.body, "conv_head")
    full = timm.create_model(name, features_only=True, out_indices=(2, 3))
    assert sum(p.numel() for p in bb.parameters()) < sum(p.numel() for p in full.parameters())
    # Truncation must not change the features: same weights, same stride-16 output as timm's full extractor.
    full.load_state_dict(bb.body.state_dict(), strict=False)
    bb.eval()
    full.eval()
    x = torch.rand(1, 3, 32, 64)
    with torch.no_grad():
        ours = bb.body.bn1(bb.body.conv_stem(x))
        ours = bb.body.blocks(ours)
        ref = full(x)[1]
    torch.testing.assert_close(ours, ref)


def test_efficientnet_drop_path_linear_over_kept_blocks() -> None:
    bb = Backbone("efficientnet_b4", drop_path_rate=0.2)
    blocks = [blk for stage in bb.body.blocks for blk in stage]
    assert len(blocks) == 22
    assert isinstance(blocks[0].drop_path, torch.nn.Identity)
    assert isinstance(blocks[-1].drop_path, DropPath)
    assert blocks[-1].drop_path.drop_prob == pytest.approx(0.2 * 21 / 22)
    assert blocks[11].drop_path.drop_prob == pytest.approx(0.2 * 11 / 22)


def test_efficientnet_batchnorm_follows_its_switch() -> None:
    # docs/reference.md#quirk-efficientnet-batchnorm-settings
    reference = Backbone("efficientnet_b0", reference_batchnorm=True)
    timm_bn = Backbone("efficientnet_b0")
    assert (reference.body.bn1.eps, reference.body.bn1.momentum) == (1e-3, 0.01)
    assert (timm_bn.body.bn1.eps, timm_bn.body.bn1.momentum) == (1e-5, 0.1)
    # the switch alone: normalisation stays ImageNet's
    assert reference.normalize == timm_bn.normalize == "imagenet"
    resnet = Backbone("resnet18", reference_batchnorm=True)  # no effect on ResNets
    assert (resnet.body.bn1.eps, resnet.body.bn1.momentum) == (1e-5, 0.1)


def test_reference_normalisation_per_family() -> None:
    # docs/reference.md#quirk-no-imagenet-normalisation
    assert resolve_normalize("resnet101", "imagenet") == "imagenet"
    assert resolve_normalize("resnet101", "reference") == "dur360bev"
    assert resolve_normalize("efficientnet_b4", "reference") == "center"
    assert resolve_normalize("efficientnet_b4", "center") == "center"
    assert Backbone("resnet18").normalize == "imagenet"  # the clean default
    effnet = Backbone("efficientnet_b0", normalize="reference")
    assert effnet.normalize == "center" and effnet.body.bn1.momentum == 0.1  # the BatchNorm switch stays off
    with pytest.raises(ValueError, match="normalize"):
        resolve_normalize("resnet18", "zscore")


@pytest.mark.parametrize(
    ("normalize", "mean", "std"),
    [("dur360bev", DUR360BEV_MEAN, DUR360BEV_STD), ("center", (0.5,) * 3, (1.0,) * 3)],
)
def test_normalisation_is_applied_before_the_body(normalize: str, mean, std) -> None:
    torch.manual_seed(0)
    bb = Backbone("resnet18", normalize=normalize).eval()
    raw = Backbone("resnet18", normalize="none").eval()
    raw.load_state_dict(bb.state_dict())
    x = torch.rand(1, 3, 32, 64)
    m = torch.tensor(mean).view(1, 3, 1, 1)
    s = torch.tensor(std).view(1, 3, 1, 1)
    with torch.no_grad():
        torch.testing.assert_close(bb(x)[0], raw((x - m) / s)[0])


def test_local_weights_from_full_model_load_and_ignore_extra_keys(tmp_path) -> None:
    full = timm.create_model("resnet18")  # has layer4 and fc, which the truncated backbone lacks
    path = tmp_path / "rn18.pth"
    torch.save({"state_dict": full.state_dict()}, path)
    bb = Backbone("resnet18", pretrained=str(path))
    torch.testing.assert_close(bb.body.conv1.weight, full.conv1.weight)
    torch.testing.assert_close(bb.body.layer3[1].bn2.running_var, full.layer3[1].bn2.running_var)


def test_local_weights_missing_keys_name_the_file(tmp_path) -> None:
    state = timm.create_model("resnet18").state_dict()
    del state["layer3.0.conv1.weight"]
    path = tmp_path / "partial.pth"
    torch.save(state, path)
    with pytest.raises(KeyError, match=r"partial\.pth.*layer3\.0\.conv1\.weight"):
        Backbone("resnet18", pretrained=str(path))


def test_local_weights_bad_file_and_bad_shapes(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        Backbone("resnet18", pretrained=str(tmp_path / "nope.pth"))
    state = timm.create_model("resnet18").state_dict()
    state["conv1.weight"] = torch.zeros(1, 1, 1, 1)
    path = tmp_path / "shapes.pth"
    torch.save(state, path)
    with pytest.raises(ValueError, match=r"shapes\.pth.*conv1\.weight"):
        Backbone("resnet18", pretrained=str(path))


def test_bad_names_and_inputs() -> None:
    with pytest.raises(ValueError, match="resnet50"):
        Backbone("resnet50")
    with pytest.raises(TypeError, match="compat"):  # named switches only, no mode string
        Backbone("resnet18", compat="paper")
    bb = Backbone("resnet18")
    with pytest.raises(ValueError, match="divisible by 16"):
        bb(torch.rand(1, 3, 40, 64))
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        bb(torch.rand(3, 32, 64))
