"""The front door (bev360.cli): every command line is checked before Hydra creates a run folder.

Each test injects one mistake a user makes on the command line and asserts the one-line refusal that names the
real key, the options or the fix, and that nothing was written.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra.core.global_hydra import GlobalHydra

from bev360 import cli
from bev360.config import ConfigTypeError
from bev360.data.errors import DatasetLayoutError
from bev360.errors import ConfigKeyError, DeviceError, UserError

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _clear_hydra():
    yield
    GlobalHydra.instance().clear()


def check(args: list[str], config: str = "train") -> None:
    checks = (cli.check_train_config,) if config == "train" else ()
    cli.check_command_line(config, args, checks)


def test_an_added_key_nothing_reads_names_the_real_key(tmp_path):
    with pytest.raises(
        ConfigKeyError, match=r"unknown config key loss\.gamma; did you mean model\.loss\.gamma\?"
    ):
        check(["+loss.gamma=5", f"data.root={tmp_path}"])


def test_a_misspelt_override_names_the_real_key_never_plus_key(tmp_path):
    with pytest.raises(ConfigKeyError, match=r"model\.loss\.gama; did you mean model\.loss\.gamma\?") as err:
        check(["model.loss.gama=2"])
    assert "+model.loss.gama" not in str(err.value)


def test_a_misspelt_parameter_added_to_a_target_names_the_parameter():
    with pytest.raises(
        ConfigTypeError, match=r"model\.loss\.gama: not a parameter of .*did you mean model\.loss\.gamma\?"
    ):
        check(["+model.loss.gama=2"])


def test_added_keys_a_target_or_an_open_mapping_reads_are_accepted(tiny_dataset):
    # BEVLoss takes pos_weight; data.class_map is an open mapping given to the data module
    check([f"data.root={tiny_dataset}", "+model.loss.pos_weight=3", "+data.class_map.car=vehicle"])


def test_a_new_key_under_a_plain_node_is_refused():
    with pytest.raises(ConfigKeyError, match=r"unknown config key paths\.foo"):
        check(["+paths.foo=1"])


def test_an_unknown_group_option_lists_the_options():
    with pytest.raises(
        cli.ConfigOptionError,
        match=r"sampler=dnese; did you mean sampler=dense\? options of sampler: coarse_fine, dense",
    ):
        check(["sampler=dnese"])


def test_a_wrong_type_names_the_key_in_one_line():
    with pytest.raises(ConfigTypeError, match=r"model\.loss\.gamma: expected float, got str 'two'"):
        check(["model.loss.gamma=two"])


def test_a_gpu_trainer_without_cuda_names_trainer_cpu(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(DeviceError, match=r"trainer\.accelerator=gpu needs a CUDA GPU.*use trainer=cpu"):
        check(["trainer=gpu"])


def test_eval_without_a_checkpoint_names_the_key():
    with pytest.raises(ConfigKeyError, match=r"bev360\.eval needs ckpt_path=\.\.\.; missing: ckpt_path"):
        check([], config="eval")


def test_a_user_given_empty_root_is_refused_and_nothing_is_written(tmp_path):
    empty = tmp_path / "mine"
    empty.mkdir()
    with pytest.raises(DatasetLayoutError, match=r"data\.root=.*mine holds no data set") as err:
        check([f"data.root={empty}"])
    message = str(err.value)
    assert "python -m bev360.data synth --out" in message and "data=dur360bev" in message
    assert "delete" not in message.lower()
    assert list(empty.iterdir()) == []


def test_a_real_layout_without_its_split_file_names_it_and_data_dur360bev(tmp_path, tiny_dataset):
    import shutil

    root = tmp_path / "real"
    shutil.copytree(tiny_dataset, root)
    shutil.rmtree(root / "metadata")
    with pytest.raises(DatasetLayoutError, match=r"no split file .*metadata/dataset_indices\.pkl") as err:
        check([f"data.root={root}"])
    assert "data=dur360bev" in str(err.value) and "delete" not in str(err.value).lower()


def test_the_default_root_may_be_generated_on_first_use(tmp_path):
    # the default root is the one folder generation is allowed into: the check lets an absent one through
    check([f"paths.data_dir={tmp_path / 'data'}"])
    assert not (tmp_path / "data").exists()  # the check writes nothing


def test_a_sweep_command_line_is_left_to_hydra():
    assert not cli.is_plain_run(["model.loss.gamma=1,2"])
    assert not cli.is_plain_run(["--cfg", "job"])
    assert cli.is_plain_run(["model.loss.gamma=1"])


def test_nearest_key_prefers_the_same_ending_then_the_spelling():
    known = ["model.loss.gamma", "model.loss.alpha", "data.batch_size", "seed"]
    assert cli.nearest_key("loss.gamma", known) == "model.loss.gamma"
    assert cli.nearest_key("data.bacth_size", known) == "data.batch_size"
    assert cli.nearest_key("zzz.qqq", known) is None


def test_every_user_error_class_shares_the_base():
    from bev360.data.errors import DatasetFormatError

    for kind in (ConfigKeyError, DeviceError, ConfigTypeError, DatasetLayoutError, DatasetFormatError):
        assert issubclass(kind, UserError)


def _run(module: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO / "src"), "HYDRA_FULL_ERROR": "0"}
    return subprocess.run(
        [sys.executable, "-m", module, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=300
    )


@pytest.mark.parametrize(
    ("module", "args", "expected"),
    [
        ("bev360.train", ["+loss.gamma=5"], "did you mean model.loss.gamma?"),
        ("bev360.train", ["model.loss.gamma=two"], "model.loss.gamma: expected float"),
        ("bev360.eval", [], "bev360.eval needs ckpt_path=..."),
    ],
)
def test_commands_refuse_in_one_line_with_exit_2_and_no_run_folder(tmp_path, module, args, expected):
    logs = tmp_path / "logs"
    proc = _run(module, *args, f"paths.log_dir={logs}", cwd=tmp_path)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout
    assert not logs.exists()  # checked before Hydra made a run folder


def test_adding_a_key_that_exists_names_the_plain_override():
    with pytest.raises(
        ConfigKeyError, match=r"seed already exists: set it with seed=\.\.\. \(without the \+\)"
    ):
        check(["+seed=1"])


def test_force_adding_a_key_that_exists_is_a_plain_change(tiny_dataset):
    check([f"data.root={tiny_dataset}", "++model.loss.gamma=3"])
