"""SearchSpace: Hydra's sweep syntax as Optuna distributions, errors that name the key, checked enqueued points."""

from __future__ import annotations

import pytest
from optuna.distributions import CategoricalDistribution, FloatDistribution, IntDistribution

from bev360.study import SearchSpace, SearchSpaceError


def test_search_space_reads_hydra_sweep_syntax():
    space = SearchSpace.parse(
        {
            "model.loss.gamma": "interval(0.0, 5.0)",
            "model.optimizer.lr": "tag(log, interval(1e-5, 1e-2))",
            "data.batch_size": "range(2, 8, 2)",
            "backbone": "choice(resnet18, efficientnet_b0)",
            "seed": "0,1,2",
        },
        ["debug=smoke", "model.loss.alpha=interval(0.25, 1.0)", "seed=7"],
    )
    d = space.distributions
    assert d["model.loss.gamma"] == FloatDistribution(0.0, 5.0)
    assert d["model.optimizer.lr"] == FloatDistribution(1e-5, 1e-2, log=True)
    assert d["data.batch_size"] == IntDistribution(2, 8, step=2)
    assert d["backbone"] == CategoricalDistribution(("resnet18", "efficientnet_b0"))
    assert d["model.loss.alpha"] == FloatDistribution(0.25, 1.0)  # a sweep on the command line is searched
    assert "seed" not in d and space.fixed == ("debug=smoke", "seed=7")  # a plain value fixes a searched key
    assert space.overrides({**{k: 1 for k in d}, "model.loss.gamma": 0.1}) == [
        "model.loss.gamma=0.1",
        *(f"{k}=1" for k in d if k != "model.loss.gamma"),
    ]
    assert space.check_point({"model.loss.gamma": 2}, "enqueue[0]") == {"model.loss.gamma": 2.0}


@pytest.mark.parametrize(
    ("params", "arguments", "needle"),
    [
        ({}, ["debug=smoke"], "searches nothing"),
        ({"x": "tag(exp, interval(0, 1))"}, [], "unknown tag"),
        ({"x": "tag(log, interval(0.0, 1.0))"}, [], "low > 0"),
        ({"x": "interval(0.0"}, [], "hydra.sweeper.params"),
        ({"x": {"low": 0}}, [], "not a sweep expression"),
    ],
)
def test_bad_search_space_names_the_key_and_the_fix(params, arguments, needle):
    with pytest.raises(SearchSpaceError, match=needle):
        SearchSpace.parse(params, arguments)


def test_enqueued_points_are_checked_against_the_space():
    space = SearchSpace.parse({"model.loss.gamma": "interval(0.0, 5.0)", "sampler": "dense,coarse_fine"})
    with pytest.raises(SearchSpaceError, match=r"enqueue\[1\].*\[0.0, 5.0\]"):
        space.check_point({"model.loss.gamma": 9.0}, "enqueue[1]")
    with pytest.raises(SearchSpaceError, match="not searched"):
        space.check_point({"model.loss.alpha": 1.0}, "enqueue[0]")
    with pytest.raises(SearchSpaceError, match="not one of"):
        space.check_point({"sampler": "sparse"}, "enqueue[0]")


def _config():
    from omegaconf import OmegaConf

    cfg = OmegaConf.create(
        {
            "seed": 0,
            "model": {"loss": {"gamma": 2.0, "alpha": 0.25}, "grid": "${grid}", "ckpt": "???"},
            "grid": {"rows": 200},
            "hydra": {"runtime": {"choices": {"backbone": "resnet18", "hydra/launcher": "basic"}}},
        }
    )
    OmegaConf.set_struct(cfg, True)
    return cfg


def test_params_keys_are_checked_against_the_composed_config():
    from bev360.study import check_keys

    params = {
        "model.loss.gamma": "interval(0.0, 5.0)",
        "backbone": "choice(resnet18, efficientnet_b0)",  # a config group
        "+model.loss.beta": "interval(0.0, 1.0)",  # an append is the user's explicit choice
        "model.grid.rows": "range(100, 200, 50)",  # under an interpolation: not known until resolved
        "model.ckpt": "choice(a, b)",  # a missing value is still a key
    }
    check_keys(params, ["seed=3", "model.loss.alpha=interval(0.1, 0.5)"], _config())


@pytest.mark.parametrize(
    ("params", "arguments", "needle"),
    [
        (
            {"model.loss.gama": "interval(0.0, 5.0)"},
            [],
            r"^hydra\.sweeper\.params: model\.loss\.gama .*model\.loss\.gamma\?",
        ),
        (
            {"model.loss.gamma": "1,2"},
            ["model.loss.alpah=interval(0.1, 0.5)"],
            r"^the command line: model\.loss\.alpah .*alpha\?",
        ),
        ({"backbon": "choice(resnet18)"}, [], r"backbon is no key of the config; did you mean backbone\?"),
        ({"seed.value": "1,2"}, [], r"seed\.value is no key"),
        ({"zzz_nothing_like_it": "1,2"}, [], r"zzz_nothing_like_it is no key of the config; see `python -m"),
    ],
)
def test_a_params_key_that_names_nothing_is_refused_naming_the_nearest_real_one(params, arguments, needle):
    from bev360.errors import UserError
    from bev360.study import UnknownParamError, check_keys

    with pytest.raises(UnknownParamError, match=needle) as err:
        check_keys(params, arguments, _config())
    assert isinstance(err.value, UserError) and "+" not in str(err.value)
