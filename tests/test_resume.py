"""Killed runs resume exactly: atomic checkpoint writes, mid-epoch resume points, the train loader's position.

The end-to-end test SIGKILLs a real ``python -m bev360.train`` in the middle of its second epoch and resumes it
with ``ckpt_path=last``; it must end where an uninterrupted run with the same seed ends, bit for bit (CPU,
``deterministic=true``).
"""

from __future__ import annotations

import errno
import json
import os
import shlex
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import lightning as L
import pytest
import torch
from lightning.fabric.plugins.io.torch_io import TorchCheckpointIO
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.demos.boring_classes import BoringModel
from torch.utils.data import DataLoader
from torchdata.stateful_dataloader import StatefulDataLoader

from bev360.callbacks import (
    AtomicCheckpointIO,
    AtomicCheckpoints,
    InterruptCheckpoint,
    ResumableModelCheckpoint,
    RNGStateCheckpoint,
    StopRequested,
    TrainingInterrupted,
    training_progress,
)
from bev360.data.datamodule import BEVDataLoader, ResumableRandomSampler
from bev360.train import train
from helpers.config import fast_overrides

# ----------------------------------------------------------------------------------------- atomic writes


def fail_after_some_bytes(monkeypatch: pytest.MonkeyPatch, fail_on: int = 1) -> list[int]:
    """Make the ``fail_on``-th ``torch.save`` into a file write half a checkpoint, then fail as a full disk does."""
    real_save = torch.save
    calls: list[int] = []

    def save(obj: Any, f: Any, *args: Any, **kwargs: Any) -> None:
        if isinstance(f, str | os.PathLike):
            real_save(obj, f, *args, **kwargs)
            return
        calls.append(1)
        if len(calls) == fail_on:
            f.write(b"PK\x03\x04" + b"\0" * 4096)  # the start of a zip archive, then the disk is full
            f.flush()
            raise OSError(errno.ENOSPC, "No space left on device")
        real_save(obj, f, *args, **kwargs)

    monkeypatch.setattr(torch, "save", save)
    return calls


def test_failed_write_keeps_the_previous_checkpoint_and_leaves_no_temporary_file(
    tmp_path: Path, monkeypatch
) -> None:
    io = AtomicCheckpointIO()
    path = tmp_path / "checkpoints" / "last.ckpt"
    io.save_checkpoint({"state_dict": {"w": torch.ones(3)}, "global_step": 1}, path)
    before = path.read_bytes()
    fail_after_some_bytes(monkeypatch)
    with pytest.raises(OSError, match="No space left"):
        io.save_checkpoint({"state_dict": {"w": torch.zeros(3)}, "global_step": 2}, path)
    assert path.read_bytes() == before
    assert torch.load(path, weights_only=True)["global_step"] == 1
    assert sorted(p.name for p in path.parent.iterdir()) == ["last.ckpt"]  # no temporary file left


def test_write_replaces_the_file_in_one_step_with_the_usual_permissions(tmp_path: Path) -> None:
    io = AtomicCheckpointIO()
    path = tmp_path / "new" / "folder" / "last.ckpt"  # folders are created
    for step in (1, 2):
        io.save_checkpoint({"state_dict": {"w": torch.full((2,), float(step))}, "global_step": step}, path)
    assert torch.load(path, weights_only=True)["global_step"] == 2
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask
    assert [p.name for p in path.parent.iterdir()] == ["last.ckpt"]


def test_atomic_checkpoints_swaps_only_lightnings_default_io(tmp_path: Path) -> None:
    trainer = L.Trainer(default_root_dir=tmp_path, logger=False, enable_progress_bar=False)
    assert type(trainer.strategy.checkpoint_io) is TorchCheckpointIO
    AtomicCheckpoints().setup(trainer, BoringModel(), "fit")
    assert isinstance(trainer.strategy.checkpoint_io, AtomicCheckpointIO)

    class OwnIO(TorchCheckpointIO):
        pass

    chosen = L.Trainer(default_root_dir=tmp_path, logger=False, plugins=[OwnIO()], enable_progress_bar=False)
    AtomicCheckpoints().setup(chosen, BoringModel(), "fit")
    assert type(chosen.strategy.checkpoint_io) is OwnIO  # an explicit choice is kept


def test_full_disk_during_a_real_fit_keeps_the_mid_epoch_checkpoint(
    compose_fast, tmp_path: Path, monkeypatch
) -> None:
    # debug=smoke: 1 epoch of 2 steps. Saves: last.ckpt at step 1 (mid-epoch, before any validation), then at the
    # end of the epoch epoch_000.ckpt and last.ckpt at step 2; the last one fails half-way.
    cfg = compose_fast(
        ["debug=smoke", "logger=none", "test=false", "callbacks.model_checkpoint.every_n_train_steps=1"]
    )
    calls = fail_after_some_bytes(monkeypatch, fail_on=3)
    with pytest.raises(OSError, match="No space left"):
        train(cfg)
    assert len(calls) == 3  # train.py wires AtomicCheckpointIO in: every save went through it
    folder = tmp_path / "run" / "checkpoints"
    assert sorted(p.name for p in folder.iterdir()) == ["epoch_000.ckpt", "last.ckpt"]  # no temporary file
    last = torch.load(folder / "last.ckpt", weights_only=True, map_location="cpu")
    assert last["global_step"] == 1  # the mid-epoch resume point, intact
    assert torch.load(folder / "epoch_000.ckpt", weights_only=True, map_location="cpu")["global_step"] == 2


# ------------------------------------------------------------------------------------ mid-epoch triggers


def saved_steps(
    tmp_path: Path, monkeypatch, batches: int = 4, accumulate: int = 1, **options: Any
) -> list[int]:
    """Global steps at which a ResumableModelCheckpoint wrote last.ckpt in one epoch of a BoringModel."""
    steps: list[int] = []
    real = ResumableModelCheckpoint._save_last_checkpoint

    def record(self, trainer, candidates):
        steps.append(trainer.global_step)
        real(self, trainer, candidates)

    monkeypatch.setattr(ResumableModelCheckpoint, "_save_last_checkpoint", record)
    callback = ResumableModelCheckpoint(dirpath=tmp_path / "ckpt", save_last=True, **options)
    trainer = L.Trainer(
        default_root_dir=tmp_path,
        max_epochs=1,
        limit_train_batches=batches,
        limit_val_batches=1,
        num_sanity_val_steps=0,
        accumulate_grad_batches=accumulate,
        callbacks=[callback],
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
    )
    trainer.fit(BoringModel())
    return steps


def test_step_trigger_adds_resume_points_inside_the_epoch(tmp_path: Path, monkeypatch) -> None:
    # every 2 steps of 6: steps 2 and 4 mid-epoch; step 6 is the epoch's last batch, saved once at its end
    assert saved_steps(tmp_path, monkeypatch, batches=6, every_n_train_steps=2) == [2, 4, 6]
    # off (the default): only the end-of-epoch save, as Lightning's ModelCheckpoint
    assert saved_steps(tmp_path / "off", monkeypatch, batches=6) == [6]


def test_time_trigger_and_no_point_inside_an_accumulation_window(tmp_path: Path, monkeypatch) -> None:
    assert saved_steps(tmp_path, monkeypatch, batches=4, train_time_interval=1e-9) == [1, 2, 3, 4]
    # 8 micro-batches, 2 per optimizer step: points only right after steps 1, 2, 3 (never between micro-batches)
    assert saved_steps(tmp_path / "acc", monkeypatch, batches=8, accumulate=2, every_n_train_steps=1) == [
        1,
        2,
        3,
        4,
    ]


@pytest.mark.parametrize(
    ("options", "key"),
    [
        ({"every_n_train_steps": -1}, "every_n_train_steps=-1"),
        ({"every_n_train_steps": 1.5}, "every_n_train_steps=1.5"),
        ({"every_n_train_steps": True}, "every_n_train_steps=True"),
        ({"train_time_interval": 0}, "train_time_interval=0"),
        ({"train_time_interval": "ten"}, "train_time_interval='ten'"),
    ],
)
def test_bad_resume_point_settings_are_refused_naming_the_key(options: dict, key: str) -> None:
    with pytest.raises(ValueError, match=f"callbacks.model_checkpoint.{key}"):
        ResumableModelCheckpoint(**options)


# ----------------------------------------------------------------------------------- the loader's position


def batches(loader: Any) -> list[list[int]]:
    return [b.tolist() for b in loader]


def test_resumable_sampler_keeps_torchs_shuffled_order_and_draws() -> None:
    data = list(range(10))
    torch.manual_seed(3)
    plain = [batches(DataLoader(data, batch_size=3, shuffle=True)) for _ in range(3)]
    after_plain = torch.rand(1)
    torch.manual_seed(3)
    loader = BEVDataLoader(data, batch_size=3, sampler=ResumableRandomSampler(data))
    ours = [batches(loader) for _ in range(3)]
    assert (
        ours == plain
    )  # the same three epochs as a plain shuffled DataLoader: published runs stay as they were
    assert torch.equal(torch.rand(1), after_plain)  # ... and the same draws from torch's default generator
    assert ours[0] != ours[1]  # a fresh permutation per epoch


@pytest.mark.parametrize("workers", [0, 1])
def test_loader_resumes_mid_epoch_and_leaves_the_global_generator_alone(workers: int) -> None:
    data = list(range(10))
    torch.manual_seed(5)
    first = BEVDataLoader(data, batch_size=2, sampler=ResumableRandomSampler(data), num_workers=workers)
    batches(first)  # one whole epoch, so the state below is of the second
    it = iter(first)
    seen = [next(it).tolist(), next(it).tolist()]
    state = first.state_dict()
    rng = torch.get_rng_state()
    rest = [b.tolist() for b in it]

    resumed = BEVDataLoader(data, batch_size=2, sampler=ResumableRandomSampler(data), num_workers=workers)
    resumed.load_state_dict(state)
    torch.set_rng_state(rng)
    assert batches(resumed) == rest
    assert torch.equal(torch.get_rng_state(), rng)  # rebuilding the position drew nothing
    assert sorted(sum(seen + rest, [])) == data


# ------------------------------------------------------------------------------- SIGKILL, then ckpt_path=last

#: 8 frames (6 train) at batch 2: 3 steps an epoch, 2 epochs. Flips on, so the generator state matters too.
KILL_RUN = [
    "deterministic=true",
    "seed=7",
    "test=false",
    "logger=none",
    "trainer.max_epochs=2",
    "trainer.num_sanity_val_steps=0",
    "model.viz_every_n_val_steps=0",
    "compat.bev_flips=true",
    "callbacks.model_checkpoint.every_n_train_steps=1",
    "~callbacks.rich_progress_bar",
    "~callbacks.lr_monitor",
    "~callbacks.bev_picture",
]
#: The kill: at the start of step 5's batch, once step 4's last.ckpt is written (epoch 2, batch 2 of 3).
KILL_STEP = 4


def cli_run(
    tiny: Path, logs: Path, task: str, name: str, *overrides: str, kill_at: int | None = None
) -> Path:
    """``python -m bev360.train`` on the tiny data into ``<logs>/<task>/runs/<name>``; returns the run dir.

    With ``kill_at``, the same entry point through ``helpers.kill_at``, which SIGKILLs it after that step.
    """
    out = logs / task / "runs" / name
    base = [o for o in fast_overrides(tiny, out, logs) if not o.startswith("paths.output_dir")]
    entry = ["bev360.train"] if kill_at is None else ["helpers.kill_at", str(kill_at)]
    command = [sys.executable, "-m", *entry, *KILL_RUN, *base, f"hydra.run.dir={out}", f"task_name={task}"]
    tests = str(Path(__file__).resolve().parent)
    env = {
        **os.environ,
        "PYTHONWARNINGS": "ignore",
        "PYTHONPATH": os.pathsep.join(filter(None, [tests, os.environ.get("PYTHONPATH")])),
    }
    proc = subprocess.run([*command, *overrides], capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == (0 if kill_at is None else -signal.SIGKILL), proc.stderr[-3000:]
    return out


def load(run: Path) -> dict[str, Any]:
    return torch.load(run / "checkpoints" / "last.ckpt", weights_only=True, map_location="cpu")


@pytest.fixture(scope="module")
def uninterrupted(tiny_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The reference: the same run, never killed (in another task, so ckpt_path=last never picks it)."""
    logs = tmp_path_factory.mktemp("uninterrupted") / "logs"
    return load(cli_run(tiny_dataset, logs, "reference", "full"))


@pytest.mark.slow
@pytest.mark.parametrize("workers", [0, 1])
def test_sigkilled_run_resumes_to_the_same_step_lr_and_weights(
    tiny_dataset: Path, tmp_path: Path, uninterrupted: dict[str, Any], workers: int
) -> None:
    logs = tmp_path / "logs"
    loader = f"data.num_workers={workers}"
    killed = cli_run(tiny_dataset, logs, "resume", "a_killed", loader, kill_at=KILL_STEP)
    at_kill = load(killed)
    assert at_kill["global_step"] == KILL_STEP and at_kill["epoch"] == 1  # killed mid-epoch 2, not at its end
    position = at_kill["Dur360BEVDataModule"]["train_loader"]  # the loader's place in that epoch was saved
    assert position["_iterator_finished"] is False
    resumed = load(cli_run(tiny_dataset, logs, "resume", "b_resumed", "ckpt_path=last", loader))

    full = uninterrupted
    assert resumed["global_step"] == full["global_step"] == 6
    assert resumed["epoch"] == full["epoch"]
    lr = [s["_last_lr"] for s in resumed["lr_schedulers"]]
    assert lr == [s["_last_lr"] for s in full["lr_schedulers"]]
    a, b = full["state_dict"], resumed["state_dict"]
    assert a.keys() == b.keys()
    different = [key for key in a if not torch.equal(a[key], b[key])]
    assert different == [], f"{len(different)} tensors differ after the resume, e.g. {different[:3]}"
    # and the weights moved after the kill: the equality is not that of two untouched models
    moved = [
        key
        for key, value in a.items()
        if value.is_floating_point() and not torch.equal(value, at_kill["state_dict"][key])
    ]
    assert len(moved) > len(a) // 2


# ------------------------------------------------------------- Ctrl-C / SIGTERM, then the printed resume command

#: 6 training frames at batch 2: 3 steps in the one epoch. The run waits at the start of step 2's batch for the
#: signal, so it stops after step 2: inside the first epoch, before any end-of-epoch checkpoint.
PAUSE_STEP = 1
SIGNAL_RUN = [o for o in KILL_RUN if not o.startswith("trainer.max_epochs")] + ["trainer.max_epochs=1"]


def test_env() -> dict[str, str]:
    tests = str(Path(__file__).resolve().parent)
    return {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [tests, os.environ.get("PYTHONPATH")]))}


def signalled_run(
    tiny: Path, logs: Path, task: str, signum: int
) -> tuple[subprocess.CompletedProcess, list[str]]:
    """``python -m bev360.train`` (through ``helpers.kill_at pause``) sent ``signum`` while it waits mid-epoch."""
    from helpers.kill_at import PAUSE_MARKER

    base = [o for o in fast_overrides(tiny, logs, logs) if not o.startswith("paths.output_dir")]
    overrides = [*SIGNAL_RUN, *base, f"task_name={task}"]
    command = [sys.executable, "-m", "helpers.kill_at", "pause", str(PAUSE_STEP), *overrides]
    proc = subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=test_env()
    )
    assert proc.stdout is not None
    lines = []
    for line in proc.stdout:  # blocks until the run waits for the signal (or ends)
        lines.append(line)
        if line.startswith(PAUSE_MARKER):
            proc.send_signal(signum)
            break
    rest, _ = proc.communicate(timeout=600)
    return subprocess.CompletedProcess(command, proc.returncode, "".join(lines) + rest, ""), overrides


def run_dirs(logs: Path, task: str) -> list[Path]:
    return sorted((logs / task / "runs").iterdir())


def test_ctrl_c_mid_epoch_saves_the_step_prints_the_resume_command_and_that_resumes_in_place(
    tiny_dataset: Path, tmp_path: Path
) -> None:
    logs = tmp_path / "logs"
    stopped, overrides = signalled_run(tiny_dataset, logs, "ctrl_c", signal.SIGINT)
    assert stopped.returncode == 130, stopped.stdout[-3000:]
    (run,) = run_dirs(logs, "ctrl_c")
    last = run / "checkpoints" / "last.ckpt"
    at_stop = load(run)
    assert at_stop["global_step"] == PAUSE_STEP + 1 and at_stop["epoch"] == 0  # the step reached, mid-epoch
    assert sorted(p.name for p in last.parent.iterdir()) == [
        "last.ckpt"
    ]  # no end-of-epoch file: not at an end
    assert not (run / "metrics.json").exists()  # not done
    hints = [line for line in stopped.stdout.splitlines() if line.startswith("interrupted by SIGINT")]
    assert len(hints) == 1, stopped.stdout[-3000:]
    expected = " ".join(["python -m bev360.train", *map(shlex.quote, overrides), "ckpt_path=last"])
    assert hints[0] == f"interrupted by SIGINT at step 2 (checkpoint: {last}); resume with: {expected}"

    # the printed command, as a user would paste it
    command = shlex.split(hints[0].split("resume with: ", 1)[1])
    assert command[:3] == ["python", "-m", "bev360.train"]
    resumed = subprocess.run(
        [sys.executable, *command[1:]], capture_output=True, text=True, timeout=600, env=test_env()
    )
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert run_dirs(logs, "ctrl_c") == [run]  # continued in its own folder, no other left behind
    assert "dirpath has changed" not in resumed.stdout + resumed.stderr
    record = json.loads((run / "metrics.json").read_text())
    assert record["resumed_from"] == {"checkpoint": str(last), "global_step": 2}
    assert record["steps"] == 3 and load(run)["global_step"] == 3
    written = (run / "metrics.json").read_bytes()

    # and once finished, ckpt_path=last says so and writes nothing
    again = subprocess.run(
        [sys.executable, *command[1:]], capture_output=True, text=True, timeout=600, env=test_env()
    )
    assert again.returncode == 0, again.stderr[-3000:]
    assert f"{run} already finished (epoch 1 of 1, metrics: {run / 'metrics.json'}); nothing to resume" in (
        again.stdout
    )
    assert run_dirs(logs, "ctrl_c") == [run]
    assert (run / "metrics.json").read_bytes() == written


def test_sigterm_mid_epoch_saves_the_step_and_exits_143(tiny_dataset: Path, tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    stopped, _ = signalled_run(tiny_dataset, logs, "sigterm", signal.SIGTERM)
    assert stopped.returncode == 143, stopped.stdout[-3000:]
    (run,) = run_dirs(logs, "sigterm")
    assert load(run)["global_step"] == PAUSE_STEP + 1
    assert not (run / "metrics.json").exists()
    assert "interrupted by SIGTERM at step 2" in stopped.stdout and "resume with: python -m bev360.train" in (
        stopped.stdout
    )


# ----------------------------------------------------------------- the interrupt callback, in process (BoringModel)


class StatefulBoring(BoringModel):
    """BoringModel on a loader that keeps its place in checkpoints, as the project's does."""

    def train_dataloader(self) -> StatefulDataLoader:
        # the same 16 rows in every fit
        data = torch.randn(16, 32, generator=torch.Generator().manual_seed(0))
        return StatefulDataLoader(list(data), batch_size=2)


class SignalAtBatch(L.Callback):
    """Send ``signum`` to this process during training batch ``batch`` (a global batch count) of the fit."""

    def __init__(self, batch: int, signum: int = signal.SIGINT, times: int = 1) -> None:
        self.batch, self.signum, self.times, self.seen = batch, signum, times, 0

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self.seen += 1
        if self.seen == self.batch + 1:
            for _ in range(self.times):
                os.kill(os.getpid(), self.signum)  # delivered now, in this thread: the handler runs here


def boring_fit(root: Path, *callbacks: L.Callback, ckpt: str | None = None, accumulate: int = 1) -> L.Trainer:
    """2 epochs of 8 batches; ModelCheckpoint keeps last.ckpt in ``root/checkpoints``; seeded, deterministic."""
    L.seed_everything(3, verbose=False)
    trainer = L.Trainer(
        default_root_dir=root,
        max_epochs=2,
        limit_val_batches=1,
        num_sanity_val_steps=0,
        accumulate_grad_batches=accumulate,
        callbacks=[
            ModelCheckpoint(dirpath=root / "checkpoints", save_last=True),
            RNGStateCheckpoint(),
            AtomicCheckpoints(),
            *callbacks,
        ],
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        deterministic=True,
    )
    trainer.fit(StatefulBoring(), ckpt_path=ckpt, weights_only=True)
    return trainer


def weights(trainer: L.Trainer) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in trainer.lightning_module.state_dict().items()}


@pytest.fixture(scope="module")
def boring_reference(tmp_path_factory: pytest.TempPathFactory) -> dict[str, torch.Tensor]:
    return weights(boring_fit(tmp_path_factory.mktemp("boring") / "full"))


@pytest.mark.parametrize(
    ("batch", "step", "epochs"),
    [
        (2, 3, 0),  # signal during batch 3 of 8: stops right after that step, mid-epoch
        (7, 8, 1),  # during the epoch's last batch: stops after that epoch's validation, at its end
    ],
)
def test_signal_stops_at_a_step_boundary_and_the_checkpoint_resumes_exactly(
    tmp_path: Path, boring_reference: dict[str, torch.Tensor], batch: int, step: int, epochs: int
) -> None:
    before = signal.getsignal(signal.SIGINT)
    interrupt = InterruptCheckpoint()
    with pytest.raises(StopRequested, match=r"^SIGINT at step \d+$") as info:
        boring_fit(tmp_path, interrupt, SignalAtBatch(batch))
    stopped = info.value.interrupted
    last = tmp_path / "checkpoints" / "last.ckpt"
    assert (stopped.signum, stopped.step, stopped.checkpoint) == (signal.SIGINT, step, str(last))
    assert stopped.exit_status == 130 and not stopped.training_done
    assert signal.getsignal(signal.SIGINT) is before  # handlers given back
    saved = torch.load(last, weights_only=True, map_location="cpu")
    assert saved["global_step"] == step
    assert training_progress(saved) == (epochs, step)

    resumer = InterruptCheckpoint()
    resumed = boring_fit(tmp_path, resumer, ckpt=str(last))
    assert resumer.resumed_from == {"checkpoint": str(last), "global_step": step}
    assert resumed.global_step == 16
    got = weights(resumed)
    assert [k for k in got if not torch.equal(got[k], boring_reference[k])] == []


def test_signal_inside_an_accumulation_window_stops_at_the_windows_step(tmp_path: Path) -> None:
    # 2 batches a step: a signal during batch 3 (the first of step 2's window) stops after batch 4, at step 2
    with pytest.raises(StopRequested, match="^SIGTERM at step 2$") as info:
        boring_fit(tmp_path, InterruptCheckpoint(), SignalAtBatch(2, signal.SIGTERM), accumulate=2)
    assert (info.value.interrupted.step, info.value.interrupted.exit_status) == (2, 143)
    assert torch.load(tmp_path / "checkpoints" / "last.ckpt", weights_only=True)["global_step"] == 2


def test_second_ctrl_c_stops_at_once_without_saving(tmp_path: Path) -> None:
    # Lightning's own interrupt: graceful shutdown and exit status 1, the checkpoint folder as it was (empty)
    with pytest.raises(SystemExit, match="1"):
        boring_fit(tmp_path, InterruptCheckpoint(), SignalAtBatch(2, times=2))
    assert not (tmp_path / "checkpoints").exists() or not any((tmp_path / "checkpoints").iterdir())


def test_signal_during_the_last_epochs_end_stops_before_the_test(tmp_path: Path) -> None:
    with pytest.raises(StopRequested, match="^SIGINT at step 16$") as info:
        boring_fit(tmp_path, InterruptCheckpoint(), SignalAtBatch(15))
    stopped = info.value.interrupted
    assert stopped.training_done and stopped.step == 16
    assert (
        "before the test; nothing to resume, evaluate it with: python -m bev360.eval ckpt_path="
        in stopped.hint
    )


def test_hint_names_the_step_and_the_resume_command_shell_quoted() -> None:
    stopped = TrainingInterrupted(
        signal.SIGINT, 37, "/r/last.ckpt", overrides=["seed=1", "data.root=/a b", "ckpt_path=x"]
    )
    assert stopped.hint == (
        "interrupted by SIGINT at step 37 (checkpoint: /r/last.ckpt); resume with: "
        "python -m bev360.train seed=1 'data.root=/a b' ckpt_path=last"
    )
    early = TrainingInterrupted(signal.SIGTERM, 0, None, overrides=["seed=1"])
    assert early.hint.endswith("nothing saved, start again with: python -m bev360.train seed=1")
    assert early.exit_status == 143
