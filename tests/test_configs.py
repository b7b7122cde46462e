"""The real config tree composes for every choice, interpolates one geometry, and rejects unknown options."""

from __future__ import annotations

import itertools
import json

import pytest
import torch
from hydra.errors import MissingConfigException
from hydra.utils import instantiate
from omegaconf import MissingMandatoryValue, OmegaConf

from bev360.geometry import BEVGrid
from bev360.lit_module import BEVLitModule
from bev360.runs import CONFIG_DIR, null_group_overrides, resolved_config
from helpers.config import TINY_COARSE_FINE, TINY_GRID, compose_config

BACKBONES = ("resnet101", "efficientnet_b4", "resnet18", "efficientnet_b0")
SAMPLERS = {"dense": "DenseSampler", "coarse_fine": "CoarseFineSampler"}
LOSSES = {"focal": "focal", "bce": "bce"}
COMPATS = ("clean", "paper")
PATHS = ["paths.output_dir=/tmp/bev360-test-out", "paths.log_dir=/tmp/bev360-test-logs"]
#: Every compat switch → the model node that reads it ("" = the module itself), and for the sampler's switches the
#: one sampler option that takes them (docs/reference.md#reference-quirks).
SWITCH_PARTS = {
    "zero_grad": "",
    "divide_accumulated_loss": "",
    "scheduler_extra_steps": "",
    "double_count_last_batch": "",
    "mask_loss_to_sampled_cells": "loss",
    "normalize": "backbone",
    "reference_batchnorm": "backbone",
    "bev_flips": "sampler",
    "shared_coarse_permutation": "sampler",
    "fine_order": "sampler",
    "embedding_coords": "sampler",
}
#: Compat switches the data options read, → the key that takes them (docs/validation.md).
DATA_SWITCHES = {"val_source": "data.val_source"}
SAMPLER_SWITCHES = {
    "dense": {"bev_flips"},
    "coarse_fine": {"shared_coarse_permutation", "fine_order", "embedding_coords"},
}


def _switch_node(model: dict, switch: str) -> dict:
    part = SWITCH_PARTS[switch]
    return model[part] if part else model


def test_group_options_on_disk_match_the_contract() -> None:
    options = {
        g: sorted(p.stem for p in (CONFIG_DIR / g).glob("*.yaml")) for g in ("backbone", "sampler", "loss")
    }
    assert options["backbone"] == sorted(BACKBONES)
    assert options["sampler"] == sorted(SAMPLERS)
    assert options["loss"] == sorted(LOSSES)


@pytest.mark.parametrize(
    ("backbone", "sampler", "loss", "compat"), list(itertools.product(BACKBONES, SAMPLERS, LOSSES, COMPATS))
)
def test_every_combination_composes(backbone: str, sampler: str, loss: str, compat: str) -> None:
    cfg = compose_config(
        "train", [f"backbone={backbone}", f"sampler={sampler}", f"loss={loss}", f"compat={compat}", *PATHS]
    )
    model = OmegaConf.to_container(cfg.model, resolve=True)
    assert model["_target_"] == "bev360.lit_module.BEVLitModule"
    assert model["backbone"]["name"] == backbone
    assert model["sampler"]["_target_"].endswith(SAMPLERS[sampler])
    assert model["sampler"]["_partial_"] is True
    assert model["loss"]["seg"] == LOSSES[loss]
    # every switch of the compat option reaches the part that reads it; no part keeps a mode string
    switches = OmegaConf.to_container(cfg.compat, resolve=True)
    for switch in SWITCH_PARTS:
        if SWITCH_PARTS[switch] == "sampler" and switch not in SAMPLER_SWITCHES[sampler]:
            assert switch not in model["sampler"]
            continue
        assert _switch_node(model, switch)[switch] == switches[switch]
    expected_val_source = "test_block" if compat == "paper" else "train_holdout"
    assert cfg.data.val_source == switches["val_source"] == expected_val_source
    for part in (model, model["backbone"], model["sampler"], model["loss"]):
        assert "compat" not in part
    assert "neck" not in model  # `neck: null`: the sampler's default neck


def test_geometry_is_one_source_for_data_and_model() -> None:
    cfg = compose_config("train", ["grid.rows=40", "grid.cols=40", "grid.resolution=2.5", *PATHS])
    resolved = resolved_config(cfg)
    assert resolved["model"]["grid"] == resolved["grid"] == resolved["data"]["grid"]
    assert resolved["model"]["camera"] == resolved["camera"]
    grid = instantiate(cfg.grid)
    assert isinstance(grid, BEVGrid) and grid.shape == (40, 40) and grid.resolution == 2.5


def test_unknown_choice_lists_the_valid_options() -> None:
    with pytest.raises(MissingConfigException, match="foo") as info:
        compose_config("train", ["sampler=foo", *PATHS])
    message = str(info.value)
    assert "foo" in message and "dense" in message and "coarse_fine" in message


def test_unknown_backbone_choice_fails_too() -> None:
    with pytest.raises(MissingConfigException, match="resnet101"):
        compose_config("train", ["backbone=resnet1000", *PATHS])


@pytest.mark.parametrize("experiment", sorted(p.stem for p in (CONFIG_DIR / "experiment").glob("*.yaml")))
def test_experiments_compose(experiment: str) -> None:
    cfg = compose_config("train", [f"experiment={experiment}", *PATHS])
    resolved_config(cfg)  # every interpolation outside `hydra` resolves
    assert cfg.task_name == experiment


def test_paper_experiments_carry_the_reference_optimisation() -> None:
    dense = compose_config("train", ["experiment=paper_dense_rn101", *PATHS])
    assert dense.model.backbone.name == "resnet101" and dense.model.sampler._target_.endswith("DenseSampler")
    assert dense.model.loss.gamma == 1.0
    cf = compose_config("train", ["experiment=paper_coarse_fine_enb4", *PATHS])
    assert cf.model.backbone.name == "efficientnet_b4" and cf.model.sampler._target_.endswith(
        "CoarseFineSampler"
    )
    assert cf.model.loss.gamma == 2.0
    for cfg in (dense, cf):
        opt, sched, tr = cfg.model.optimizer, cfg.model.scheduler, cfg.trainer
        assert (opt._target_, opt.lr, opt.weight_decay, opt.eps) == ("torch.optim.AdamW", 5e-5, 1e-7, 1e-8)
        assert sched._target_ == "torch.optim.lr_scheduler.OneCycleLR" and sched.max_lr == 5e-5
        assert (sched.pct_start, sched.anneal_strategy, sched.div_factor, sched.final_div_factor) == (
            0.05,
            "linear",
            25.0,
            1e4,
        )
        assert cfg.model.scheduler_extra_steps == 100
        assert (tr.max_steps, tr.accumulate_grad_batches, tr.gradient_clip_val) == (4000, 5, 5.0)
        assert cfg.data.batch_size == 6 and cfg.data.image_size is None and tr.accelerator == "gpu"


def test_quickstart_is_a_cpu_run_on_synthetic_data() -> None:
    cfg = compose_config("train", ["experiment=quickstart", *PATHS])
    assert cfg.trainer.accelerator == "cpu" and cfg.model.backbone.pretrained is None
    assert cfg.data._target_.endswith("Dur360BEVDataModule") and cfg.data.synthetic is not None
    h, w = cfg.data.image_size
    assert h % 16 == 0 and w % 16 == 0 and w == 2 * h
    # Targets and IoUs on the benchmark grid; only the sampler's lattice is coarser.
    assert (cfg.grid.rows, cfg.grid.cols, cfg.grid.resolution) == (200, 200, 0.5)
    assert cfg.data.grid.rows == 200
    model = instantiate(cfg.model)
    assert model.grid.shape == (200, 200) and model.net.out_grid.shape == (200, 200)
    assert model.net.grid.shape == (100, 100) and model.net.upsample == 2
    assert model.val_iou.grid.shape == (200, 200)


@pytest.mark.parametrize("debug", ["smoke", "overfit"])
def test_debug_configs_compose(debug: str) -> None:
    cfg = compose_config("train", [f"debug={debug}", *PATHS])
    resolved_config(cfg)
    assert cfg.trainer.accelerator == "cpu"
    if debug == "overfit":
        assert cfg.trainer.overfit_batches == 1


def test_eval_config_requires_a_checkpoint() -> None:
    cfg = compose_config("eval", PATHS)
    with pytest.raises(MissingMandatoryValue, match="Missing mandatory value: ckpt_path"):
        _ = cfg.ckpt_path
    cfg = compose_config("eval", ["ckpt_path=/some/file.ckpt", *PATHS])
    assert cfg.ckpt_path == "/some/file.ckpt" and cfg.trainer.devices == 1 and "csv" in cfg.logger


def test_seed_zero_and_null_survive_composition() -> None:
    assert compose_config("train", ["seed=0", *PATHS]).seed == 0
    assert compose_config("train", ["seed=null", *PATHS]).seed is None


def test_deterministic_flag_reaches_the_trainer() -> None:
    assert compose_config("train", ["deterministic=true", *PATHS]).trainer.deterministic is True
    assert compose_config("train", PATHS).trainer.deterministic is False


def test_neck_is_absent_by_default_and_selectable() -> None:
    assert "neck" not in compose_config("train", PATHS).model
    cfg = compose_config("train", ["neck=agp", *PATHS])
    assert cfg.model.neck._target_ == "bev360.models.necks.AGPNeck" and cfg.model.neck._partial_


def test_wandb_mode_follows_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("WANDB_MODE", raising=False)
    cfg = compose_config("train", ["logger=default", *PATHS])
    assert set(cfg.logger) == {"csv", "wandb"}
    assert cfg.logger.wandb.mode == "offline"
    assert cfg.logger.wandb.save_dir == "/tmp/bev360-test-out"
    monkeypatch.setenv("WANDB_MODE", "disabled")
    assert compose_config("train", ["logger=wandb", *PATHS]).logger.wandb.mode == "disabled"


def test_logger_null_composes() -> None:
    assert not compose_config("train", ["logger=none", *PATHS]).get("logger")
    assert null_group_overrides(["logger=null", "callbacks=null", "neck=agp", "seed=null"]) == [
        "logger=none",
        "callbacks=none",
        "neck=agp",
        "seed=null",
    ]


def test_dense_data_root_comes_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DUR360BEV_ROOT", "/datasets/dur360bev")
    cfg = compose_config("train", ["data=dur360bev", *PATHS])
    assert cfg.data.root == "/datasets/dur360bev" and cfg.data.synthetic is None


@pytest.mark.parametrize(
    ("backbone", "sampler", "extra"),
    [("resnet18", "dense", []), ("efficientnet_b0", "coarse_fine", TINY_COARSE_FINE)],
)
def test_model_instantiates_and_predicts_on_the_grid(backbone: str, sampler: str, extra: list[str]) -> None:
    cfg = compose_config("train", [f"backbone={backbone}", f"sampler={sampler}", *TINY_GRID, *extra, *PATHS])
    model = instantiate(cfg.model)
    assert isinstance(model, BEVLitModule)
    assert type(model.net.sampler).__name__ == SAMPLERS[sampler]
    assert model.net.backbone.name == backbone
    model.eval()
    with torch.no_grad():
        out = model(torch.rand(1, 3, 64, 128))
    assert out["seg"].shape == (1, 1, 40, 40) and out["offset"].shape == (1, 2, 40, 40)
    assert bool(out["mask"].all())  # evaluation predicts every cell
    assert 0 < model.params_m == sum(p.numel() for p in model.net.parameters()) / 1e6


def test_compat_options_set_the_same_switches_with_opposite_values() -> None:
    clean = OmegaConf.to_container(compose_config("train", PATHS).compat)
    paper = OmegaConf.to_container(compose_config("train", ["compat=paper", *PATHS]).compat)
    assert (clean.pop("name"), paper.pop("name")) == ("clean", "paper")
    assert set(clean) == set(paper) == set(SWITCH_PARTS) | set(DATA_SWITCHES)
    assert all(clean[key] != paper[key] for key in clean)  # paper turns every quirk on


@pytest.mark.parametrize("switch", sorted(SWITCH_PARTS | DATA_SWITCHES))
def test_one_switch_alone_changes_only_its_part(switch: str) -> None:
    """`compat.<switch>=<paper value>` on top of compat=clean changes that one key of the model config."""
    paper = compose_config("train", ["compat=paper", *PATHS]).compat[switch]
    value = str(paper).lower() if isinstance(paper, bool) else paper
    sampler = [f"sampler={s}" for s, names in SAMPLER_SWITCHES.items() if switch in names]
    base = [*sampler, "backbone=efficientnet_b0", *PATHS]
    clean = resolved_config(compose_config("train", base))
    flipped = resolved_config(compose_config("train", [*base, f"compat.{switch}={value}"]))
    assert flipped["compat"] == {**clean["compat"], switch: paper} and flipped["compat"]["name"] == "clean"
    a, b = _leaves(clean), _leaves(flipped)
    changed = {k for k in a.keys() | b.keys() if a.get(k) != b.get(k)}
    part = DATA_SWITCHES.get(switch) or ".".join(filter(None, ("model", SWITCH_PARTS[switch], switch)))
    assert changed == {f"compat.{switch}", part}


def _leaves(node: object, prefix: str = "") -> dict[str, object]:
    """A nested dict as {dotted.path: leaf value}."""
    if not isinstance(node, dict):
        return {prefix: node}
    return {
        k: v
        for key, sub in node.items()
        for k, v in _leaves(sub, f"{prefix}.{key}" if prefix else key).items()
    }


def test_bev_flips_alone_flips_only_the_dense_model() -> None:
    clean = instantiate(compose_config("train", [*TINY_GRID, *PATHS]).model)
    flips = instantiate(compose_config("train", ["compat.bev_flips=true", *TINY_GRID, *PATHS]).model)
    assert flips.net.sampler.bev_flips and flips.net.rand_flip
    assert not clean.net.sampler.bev_flips and not clean.net.rand_flip
    # everything else stays clean
    assert flips.hparams == clean.hparams and flips.loss.mask_loss_to_sampled_cells
    assert flips.net.backbone.normalize == "imagenet" and not flips.val_iou.double_count_last


def test_paper_compat_reaches_metric_loss_and_backbone() -> None:
    cfg = compose_config("train", ["compat=paper", *TINY_GRID, *PATHS])
    model = instantiate(cfg.model)
    assert not model.hparams.zero_grad and not model.hparams.divide_accumulated_loss
    assert model.hparams.scheduler_extra_steps == 100 and not model.loss.mask_loss_to_sampled_cells
    assert model.val_iou.double_count_last and model.test_iou.double_count_last
    assert model.net.backbone.normalize == "dur360bev"  # resnet under paper: the dataset statistics
    clean = instantiate(compose_config("train", [*TINY_GRID, *PATHS]).model)
    assert not clean.val_iou.double_count_last and clean.net.backbone.normalize == "imagenet"


# ------------------------------------------------------------------------------------ every option × experiment
#: Experiments a user starts from (None: the base config); the paper presets on the synthetic set.
EXPERIMENTS = (None, "quickstart", "paper_dense_rn101", "paper_coarse_fine_enb4")
PRODUCT = list(
    itertools.product(
        EXPERIMENTS,
        SAMPLERS,
        ("resnet18", "efficientnet_b0"),
        ("upsample_concat", "agp"),
        LOSSES,
        COMPATS,
    )
)
NECKS = {"upsample_concat": "UpsampleConcatNeck", "agp": "AGPNeck"}


def _experiment(experiment: str | None) -> list[str]:
    return [] if experiment is None else [f"experiment={experiment}", "data=synthetic"]


def test_the_product_has_every_combination() -> None:
    assert len(PRODUCT) == 128 == len(set(PRODUCT))
    assert set(NECKS) == {p.stem for p in (CONFIG_DIR / "neck").glob("*.yaml")}


#: Keys of the resolved ``model`` node the network does not read (the module's own switches, the loss, the
#: optimisation): combinations equal in everything else build the same network.
NOT_THE_NET = {
    "loss",
    "optimizer",
    "scheduler",
    "zero_grad",
    "divide_accumulated_loss",
    "double_count_last_batch",
    "scheduler_extra_steps",
    "scheduler_interval",
    "viz_every_n_val_steps",
    "ranges_m",
    "max_consecutive_skipped_steps",
}
#: Network configs (JSON of the resolved ``model`` node less ``NOT_THE_NET``) whose build passed every check, with
#: the combination that built it: each distinct network is built once per session, not once per loss and compat.
BUILT_NETS: dict[str, tuple] = {}


def _net_key(model: dict) -> str:
    return json.dumps({k: v for k, v in model.items() if k not in NOT_THE_NET}, sort_keys=True, default=str)


def test_the_net_key_tells_networks_apart_and_ignores_what_the_net_does_not_read() -> None:
    base = resolved_config(compose_config("train", PATHS))["model"]
    assert _net_key({**base, "loss": {"seg": "bce"}, "zero_grad": not base["zero_grad"]}) == _net_key(base)
    for key, value in (("neck", {"out_channels": 7}), ("lattice_stride", 3), ("channels_last", False)):
        assert _net_key({**base, key: value}) != _net_key(base), key
    paper = resolved_config(compose_config("train", ["compat=paper", *PATHS]))["model"]
    assert _net_key(paper) != _net_key(
        base
    )  # compat=paper sets the backbone's and the sampler's switches too


@pytest.mark.parametrize(("experiment", "sampler", "backbone", "neck", "loss", "compat"), PRODUCT)
def test_every_option_builds_inside_every_experiment(
    experiment: str | None, sampler: str, backbone: str, neck: str, loss: str, compat: str
) -> None:
    overrides = [
        f"sampler={sampler}",
        f"backbone={backbone}",
        f"neck={neck}",
        f"loss={loss}",
        f"compat={compat}",
    ]
    cfg = compose_config("train", [*_experiment(experiment), *overrides, *PATHS])
    resolved = resolved_config(cfg)  # every interpolation outside `hydra` resolves
    model_cfg = resolved["model"]
    paper = compat == "paper"  # the experiment keeps the compat option's switches
    assert model_cfg["zero_grad"] is not paper and model_cfg["double_count_last_batch"] is paper
    assert model_cfg["backbone"]["reference_batchnorm"] is paper
    # the loss, which the network does not read, is built for every combination
    loss_fn = instantiate(cfg.model.loss)
    assert loss_fn.seg == loss and loss_fn.mask_loss_to_sampled_cells is not paper
    datamodule = instantiate(cfg.data)
    assert datamodule.hparams.get("image_size", cfg.data.image_size) == cfg.data.image_size
    key = _net_key(model_cfg)
    if key in BUILT_NETS:
        # the network config of a combination built and checked already: only the loss, the module's switches
        # (both checked above) or the experiment differ, never a part of the network or the compat option
        built = BUILT_NETS[key]
        assert (*built[1:4], built[5]) == (sampler, backbone, neck, compat)
        return
    torch.manual_seed(0)
    model = instantiate(cfg.model)
    net = model.net
    assert type(net.sampler).__name__ == SAMPLERS[sampler]
    assert type(net.neck).__name__ == NECKS[neck]
    assert net.backbone.name == backbone and model.loss.seg == loss
    assert model.hparams.zero_grad is not paper and model.loss.mask_loss_to_sampled_cells is not paper
    assert net.backbone.reference_batchnorm is paper and model.val_iou.double_count_last is paper
    # one BEV width and one neck width, honoured by whichever sampler and neck were chosen
    assert net.neck.out_channels == net.sampler.in_channels
    assert net.neck.out_channels == cfg.model.neck.out_channels
    s = net.sampler
    bev_width = s.compressor[0].out_channels if sampler == "dense" else s.height_mlp[-1].out_features
    assert bev_width == cfg.model.sampler.get("bev_channels", 128)
    # the experiment's lattice, whatever the sampler
    assert net.grid == instantiate(cfg.grid).coarsened(cfg.model.lattice_stride, cfg.model.lattice_heights)
    BUILT_NETS[key] = (experiment, sampler, backbone, neck, loss, compat)


def test_quickstart_keeps_its_budget_with_the_coarse_fine_sampler() -> None:
    """`experiment=quickstart sampler=coarse_fine` is the quickstart with the other sampler: same lattice, widths,
    neck, frames, schedule and precision."""
    dense = compose_config("train", ["experiment=quickstart", *PATHS])
    cf = compose_config("train", ["experiment=quickstart", "sampler=coarse_fine", *PATHS])
    for key in ("data", "trainer", "grid"):
        assert resolved_config(dense)[key] == resolved_config(cf)[key]
    for key in ("lattice_stride", "lattice_heights", "optimizer", "scheduler", "loss", "neck"):
        assert resolved_config(dense)["model"][key] == resolved_config(cf)["model"][key]
    model = instantiate(cf.model)
    assert type(model.net.sampler).__name__ == "CoarseFineSampler"
    assert model.net.grid.shape == (100, 100) and model.net.upsample == 2
    assert model.net.sampler.height_mlp[-1].out_features == 64  # the quickstart's BEV width
    assert model.net.neck.out_channels == 64 and type(model.net.neck).__name__ == "UpsampleConcatNeck"
    model.eval()
    with torch.no_grad():
        out = model(torch.rand(1, 3, 64, 128))
    assert out["seg"].shape == (1, 1, 200, 200)


@pytest.mark.parametrize("debug", sorted(p.stem for p in (CONFIG_DIR / "debug").glob("*.yaml")))
@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_every_debug_config_builds_inside_every_experiment(debug: str, experiment: str | None) -> None:
    cfg = compose_config("train", [*_experiment(experiment), f"debug={debug}", *PATHS])
    resolved_config(cfg)
    assert cfg.trainer.accelerator == "cpu"
    torch.manual_seed(0)
    model = instantiate(cfg.model)
    instantiate(cfg.data)
    trainer = instantiate(cfg.trainer, logger=False, enable_progress_bar=False)
    assert trainer.max_epochs == cfg.trainer.max_epochs
    if debug == "smoke":
        assert cfg.data.image_size == [64, 128] and trainer.limit_train_batches == 2
        model.eval()
        with torch.no_grad():
            out = model(torch.rand(1, 3, *cfg.data.image_size))
        assert out["seg"].shape == (1, 1, cfg.grid.rows, cfg.grid.cols)


@pytest.mark.parametrize("trainer", sorted(p.stem for p in (CONFIG_DIR / "trainer").glob("*.yaml")))
@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_every_trainer_option_composes_inside_every_experiment(trainer: str, experiment: str | None) -> None:
    """Each trainer node resolves to keyword arguments Lightning's Trainer accepts (built where the hardware exists)."""
    import inspect

    from lightning.pytorch import Trainer

    cfg = compose_config("train", [*_experiment(experiment), f"trainer={trainer}", *PATHS])
    kwargs = OmegaConf.to_container(cfg.trainer, resolve=True)
    target = kwargs.pop("_target_")
    assert target == "lightning.pytorch.trainer.Trainer"
    plugins = kwargs.pop("plugins", None)
    inspect.signature(Trainer).bind(**kwargs)  # raises TypeError on a key Trainer does not take
    for node in plugins or []:
        instantiate(node)
    if kwargs["accelerator"] == "cpu":
        built = instantiate(cfg.trainer, logger=False, enable_progress_bar=False)
        assert built.max_steps == cfg.trainer.max_steps
