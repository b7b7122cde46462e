"""Necks: shapes for any input widths, reference parameter counts, both inputs used."""

from __future__ import annotations

import pytest
import torch

from bev360.models.necks import AGPNeck, UpsampleConcatNeck


@pytest.mark.parametrize("cls", [UpsampleConcatNeck, AGPNeck])
@pytest.mark.parametrize("in_channels", [(7, 13), (40, 112)])
def test_output_shape_for_any_widths(cls, in_channels) -> None:
    neck = cls(in_channels)
    f8 = torch.rand(2, in_channels[0], 6, 10)
    f16 = torch.rand(2, in_channels[1], 3, 5)
    out = neck([f8, f16])
    assert neck.out_channels == 128
    assert out.shape == (2, 128, 6, 10)


def test_reference_parameter_counts() -> None:
    # docs/reference.md#dense-parameter-counts (9,437,184 + 65,664) and #coarse-fine-parameter-counts
    # (412,800).
    assert sum(p.numel() for p in UpsampleConcatNeck((512, 1024)).parameters()) == 9_502_848
    assert sum(p.numel() for p in AGPNeck((56, 160)).parameters()) == 412_800


def test_upsample_concat_widths_are_configurable() -> None:
    neck = UpsampleConcatNeck((8, 16), mid_channels=32, out_channels=64)
    assert neck([torch.rand(1, 8, 4, 4), torch.rand(1, 16, 2, 2)]).shape == (1, 64, 4, 4)


@pytest.mark.parametrize("cls", [UpsampleConcatNeck, AGPNeck])
def test_both_scales_reach_the_output(cls) -> None:
    neck = cls((4, 6))
    f8 = torch.rand(1, 4, 8, 8, requires_grad=True)
    f16 = torch.rand(1, 6, 4, 4, requires_grad=True)
    neck([f8, f16]).square().sum().backward()
    assert f8.grad.abs().sum() > 0
    assert f16.grad.abs().sum() > 0


def test_wrong_channels_or_arity_raise() -> None:
    neck = AGPNeck((4, 6))
    with pytest.raises(ValueError, match=r"in_channels=\(4, 6\).*\(5, 6\)"):
        neck([torch.rand(1, 5, 8, 8), torch.rand(1, 6, 4, 4)])
    with pytest.raises(ValueError, match="stride-8, stride-16"):
        neck([torch.rand(1, 4, 8, 8)])
