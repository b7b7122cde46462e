"""Tests for bev360.metrics: range-cropped ΣI/ΣU IoU, the reference double count, DDP sync, efficiency score."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch import nn

from bev360.geometry import BEVGrid
from bev360.metrics import RangeIoU, count_parameters, eff_score

SMALL = BEVGrid(rows=40, cols=40, resolution=2.5)
#: Crops of SMALL written out by hand: a 100/50/20 m square at 2.5 m per cell is 40/20/8 cells, centred.
SMALL_CROPS = {"iou_100": slice(0, 40), "iou_50": slice(10, 30), "iou_20": slice(16, 24)}
RATE_KEYS = {f"{k}_{r}" for k in ("precision", "recall") for r in (100, 50, 20)}


def _ious(values: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The IoU entries of a RangeIoU.compute() result."""
    return {k: v for k, v in values.items() if k.startswith("iou_")}


def _random_batches(
    n: int, b: int = 3, size: int = 40, seed: int = 0
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(n):
        logits = torch.randn(b, 1, size, size, generator=g) - 0.8
        target = (torch.rand(b, 1, size, size, generator=g) > 0.75).float()
        out.append((logits, target))
    return out


def _numpy_ratio_of_sums(batches, crops=SMALL_CROPS, repeat_last: bool = False) -> dict[str, float]:
    """Dataset-level IoU computed independently in numpy: Σ intersections / Σ unions."""
    if repeat_last:
        batches = [*batches, batches[-1]]
    result = {}
    for name, s in crops.items():
        inter = union = 0
        for logits, target in batches:
            p = logits.numpy()[:, 0, s, s] > 0
            t = target.numpy()[:, 0, s, s] > 0.5
            inter += int(np.logical_and(p, t).sum())
            union += int(np.logical_or(p, t).sum())
        result[name] = inter / union if union else 0.0
    return result


def test_crop_slices_on_small_grid() -> None:
    metric = RangeIoU(grid=SMALL)
    assert metric.names == ("iou_100", "iou_50", "iou_20")
    assert [c for c in metric.crops] == [(s, s) for s in SMALL_CROPS.values()]


def test_default_grid_crops_are_the_reference_regions() -> None:
    metric = RangeIoU()
    assert metric.crops == (
        (slice(0, 200), slice(0, 200)),
        (slice(50, 150), slice(50, 150)),
        (slice(80, 120), slice(80, 120)),
    )


def test_crop_changes_which_cells_count() -> None:
    metric = RangeIoU(grid=SMALL)
    logits = torch.full((1, 1, 40, 40), -5.0)
    target = torch.zeros(1, 1, 40, 40)
    target[0, 0, 20, 20] = 1.0
    logits[0, 0, 20, 20] = 5.0  # hit in every crop
    logits[0, 0, 12, 12] = 5.0  # false positive inside 50 m, outside 20 m
    logits[0, 0, 2, 2] = 5.0  # false positive outside 50 m
    metric.update(logits, target)
    out = metric.compute()
    assert out["iou_100"].item() == pytest.approx(1 / 3)
    assert out["iou_50"].item() == pytest.approx(1 / 2)
    assert out["iou_20"].item() == pytest.approx(1.0)


def test_ratio_of_sums_matches_numpy() -> None:
    batches = _random_batches(5)
    metric = RangeIoU(grid=SMALL)
    for logits, target in batches:
        metric.update(logits, target)
    out = metric.compute()
    expected = _numpy_ratio_of_sums(batches)
    assert set(out) == set(expected) | RATE_KEYS
    for name, value in expected.items():
        assert 0.05 < value < 0.95  # a non-degenerate check
        assert out[name].dtype == torch.float32
        assert out[name].item() == pytest.approx(value, rel=1e-6)


def test_precision_and_recall_per_range_match_numpy() -> None:
    batches = _random_batches(4, seed=3)
    metric = RangeIoU(grid=SMALL)
    for logits, target in batches:
        metric.update(logits, target)
    rates = metric.rates()
    assert set(rates) == RATE_KEYS
    # compute() carries the same rates (the entries DDP syncs)
    computed = metric.compute()
    assert all(torch.equal(computed[k], rates[k]) for k in RATE_KEYS)
    for name, s in SMALL_CROPS.items():
        r = name.removeprefix("iou_")
        p = np.concatenate([lg.numpy()[:, 0, s, s] > 0 for lg, _ in batches])
        t = np.concatenate([tg.numpy()[:, 0, s, s] > 0.5 for _, tg in batches])
        tp = np.logical_and(p, t).sum()
        assert rates[f"precision_{r}"].item() == pytest.approx(tp / p.sum(), rel=1e-6)
        assert rates[f"recall_{r}"].item() == pytest.approx(tp / t.sum(), rel=1e-6)
        assert 0.05 < tp / p.sum() < 0.95 and 0.05 < tp / t.sum() < 0.95
    # nothing predicted, nothing labelled: 0, not NaN
    empty = RangeIoU(grid=SMALL)
    empty.update(torch.full((1, 1, 40, 40), -5.0), torch.zeros(1, 1, 40, 40))
    assert all(v.item() == 0.0 for v in empty.rates().values())


def test_ratio_of_sums_differs_from_mean_of_batch_ious() -> None:
    metric = RangeIoU(ranges_m=(100,), grid=SMALL)
    # Batch 1: one perfect cell (IoU 1). Batch 2: 9 cells predicted, none labelled (IoU 0).
    l1, t1 = torch.full((1, 1, 40, 40), -1.0), torch.zeros(1, 1, 40, 40)
    l1[0, 0, 0, 0], t1[0, 0, 0, 0] = 1.0, 1.0
    l2, t2 = torch.full((1, 1, 40, 40), -1.0), torch.zeros(1, 1, 40, 40)
    l2[0, 0, :3, :3] = 1.0
    per_batch = []
    for logits, target in ((l1, t1), (l2, t2)):
        single = RangeIoU(ranges_m=(100,), grid=SMALL)
        single.update(logits, target)
        per_batch.append(single.compute()["iou_100"].item())
        metric.update(logits, target)
    total = metric.compute()["iou_100"].item()
    assert per_batch == [1.0, 0.0]
    assert total == pytest.approx(1 / 10)
    assert abs(total - np.mean(per_batch)) > 0.3


def test_threshold_zero_logit_is_negative() -> None:
    metric = RangeIoU(ranges_m=(100,), grid=SMALL)
    logits = torch.zeros(1, 1, 40, 40)
    target = torch.zeros(1, 1, 40, 40)
    target[0, 0, 5, 5] = 1.0
    logits[0, 0, 6, 6] = 1e-4
    metric.update(logits, target)
    # Only the 1e-4 cell is predicted: U = 2, I = 0.
    assert metric.union.tolist() == [2] and metric.intersection.tolist() == [0]


def test_empty_union_gives_zero_and_eps_matches_reference() -> None:
    metric = RangeIoU(grid=SMALL)
    metric.update(torch.full((2, 1, 40, 40), -3.0), torch.zeros(2, 1, 40, 40))
    assert all(v.item() == 0.0 for v in metric.compute().values())

    logits, target = _random_batches(1, seed=2)[0]
    ref = RangeIoU(grid=SMALL, eps=1e-4)
    ref.update(logits, target)
    inter, union = ref.intersection.double(), ref.union.double()
    expected = inter / (1e-4 + union)
    got = torch.stack(list(_ious(ref.compute()).values())).double()
    torch.testing.assert_close(got, expected, rtol=1e-6, atol=0)
    assert not torch.equal(got, (inter / union))


def test_double_count_adds_last_batch_again() -> None:
    batches = _random_batches(4, seed=3)
    plain = RangeIoU(grid=SMALL)
    legacy = RangeIoU(grid=SMALL, double_count_last=True)
    for logits, target in batches:
        plain.update(logits, target)
        legacy.update(logits, target)
    expected = _numpy_ratio_of_sums(batches, repeat_last=True)
    out_legacy, out_plain = legacy.compute(), plain.compute()
    for name, value in expected.items():
        assert out_legacy[name].item() == pytest.approx(value, rel=1e-6)
        assert out_legacy[name].item() != pytest.approx(out_plain[name].item(), rel=1e-6)


def test_forward_returns_batch_value_and_keeps_running_totals() -> None:
    batches = _random_batches(3, seed=4)
    metric = RangeIoU(grid=SMALL, double_count_last=True)
    for logits, target in batches:
        batch_value = metric(logits, target)
        expected_batch = _numpy_ratio_of_sums([(logits, target)])
        for name, value in expected_batch.items():
            assert batch_value[name].item() == pytest.approx(value, rel=1e-6)
    expected = _numpy_ratio_of_sums(batches, repeat_last=True)
    for name, value in _ious(metric.compute()).items():
        assert value.item() == pytest.approx(expected[name], rel=1e-6)


def test_reset_clears_everything() -> None:
    first, second = _random_batches(2, seed=5)
    metric = RangeIoU(grid=SMALL, double_count_last=True)
    metric.update(*first)
    metric.reset()
    assert metric.intersection.sum() == 0 and metric.last_union.sum() == 0
    metric.update(*second)
    expected = _numpy_ratio_of_sums([second])
    for name, value in _ious(metric.compute()).items():
        assert value.item() == pytest.approx(expected[name], rel=1e-6)


@pytest.mark.parametrize(
    "logits_shape,target_shape",
    [
        ((2, 40, 40), (2, 40, 40)),  # channel dimension missing
        ((2, 2, 40, 40), (2, 2, 40, 40)),  # two channels
        ((2, 1, 200, 200), (2, 1, 200, 200)),  # default-grid maps into a small-grid metric
        ((2, 1, 40, 40), (1, 1, 40, 40)),  # batch mismatch
    ],
)
def test_bad_shapes_raise(logits_shape: tuple, target_shape: tuple) -> None:
    metric = RangeIoU(grid=SMALL)
    with pytest.raises(ValueError, match=r"\(B, 1, 40, 40\)"):
        metric.update(torch.zeros(logits_shape), torch.zeros(target_shape))


def test_bad_construction_raises() -> None:
    with pytest.raises(ValueError, match="ranges_m"):
        RangeIoU(ranges_m=(120,), grid=SMALL)  # larger than the 100 m grid
    with pytest.raises(ValueError, match="ranges_m"):
        RangeIoU(ranges_m=(), grid=SMALL)
    with pytest.raises(ValueError, match="duplicate"):
        RangeIoU(ranges_m=(50, 50), grid=SMALL)
    with pytest.raises(TypeError, match="BEVGrid"):
        RangeIoU(grid={"rows": 40})


def test_states_are_int64_sums() -> None:
    metric = RangeIoU(grid=SMALL)
    for name in ("intersection", "union", "last_intersection", "last_union", "predicted", "labelled"):
        assert getattr(metric, name).dtype == torch.int64


# ---------------------------------------------------------------------------- DDP


def _ddp_worker(rank: int, world_size: int, init_file: str, out_dir: str) -> None:
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world_size)
    try:
        plain = RangeIoU(grid=SMALL)
        legacy = RangeIoU(grid=SMALL, double_count_last=True)
        local = RangeIoU(grid=SMALL, sync_on_compute=False)  # this rank's batches only, for contrast
        for logits, target in _random_batches(6, seed=11)[rank::world_size]:
            plain.update(logits, target)
            legacy.update(logits, target)
            local.update(logits, target)
        values = {
            "plain": {k: v.item() for k, v in plain.compute().items()},
            "rates": {k: v.item() for k, v in plain.rates().items()},
            "legacy": {k: v.item() for k, v in legacy.compute().items()},
            "local": {k: v.item() for k, v in local.compute().items()},
        }
        torch.save(values, f"{out_dir}/rank{rank}.pt")
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_ddp_two_processes_match_single_process(tmp_path) -> None:
    # Marked slow: 5-9 s on 2 shared cores, mostly process start-up.
    # Each of 2 gloo processes sees half the batches (rank 0: 0, 2, 4; rank 1: 1, 3, 5); compute() must sync.
    mp.spawn(_ddp_worker, args=(2, str(tmp_path / "pg_init"), str(tmp_path)), nprocs=2, join=True)
    batches = _random_batches(6, seed=11)
    single = RangeIoU(grid=SMALL)
    for logits, target in batches:
        single.update(logits, target)
    expected = {k: v.item() for k, v in single.compute().items()}
    assert set(expected) == set(SMALL_CROPS) | RATE_KEYS
    # Under DDP the reference double count repeats every process's last batch (here batches 4 and 5).
    expected_legacy = _numpy_ratio_of_sums([*batches, batches[4], batches[5]])
    for rank in range(2):
        got = torch.load(tmp_path / f"rank{rank}.pt")
        # IoUs, precision and recall: all the single-process values, on every rank
        for name, value in expected.items():
            assert got["plain"][name] == pytest.approx(value, rel=1e-6)
        for name in RATE_KEYS:
            assert got["rates"][name] == pytest.approx(expected[name], rel=1e-6)
            assert 0.05 < expected[name] < 0.95
        for name in SMALL_CROPS:
            assert got["legacy"][name] == pytest.approx(expected_legacy[name], rel=1e-6)
        # A rank's own batches give other rates: a rank-local value would have failed the checks above.
        assert any(abs(got["local"][k] - expected[k]) > 1e-4 for k in RATE_KEYS)


# ---------------------------------------------------------------------------- efficiency and parameters


def test_eff_score_paper_scale() -> None:
    assert round(eff_score(0.326, 8.40), 2) == 3.88
    assert eff_score(torch.tensor(0.5), 42.04) == pytest.approx(50 / 42.04)
    with pytest.raises(ValueError, match="fraction"):
        eff_score(32.6, 8.40)
    with pytest.raises(ValueError, match="params_m"):
        eff_score(0.3, 0.0)


def test_count_parameters() -> None:
    net = nn.Sequential(nn.Linear(3, 4), nn.Linear(4, 2))  # 16 + 10
    assert count_parameters(net) == 26
    net[1].weight.requires_grad_(False)
    assert count_parameters(net) == 26
    assert count_parameters(net, trainable_only=True) == 18
    shared = nn.Sequential(net[0], net[0])
    assert count_parameters(shared) == 16
