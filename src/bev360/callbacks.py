"""Lightning callbacks of a bev360 run: BEV pictures for the loggers, per-rank RNG state in checkpoints, mid-epoch
resume points, atomic checkpoint writes and a resumable stop on SIGINT / SIGTERM; and the process-wide torch settings a run applies before fitting
(warn-only determinism, float32 matmul precision, per-rank random streams).
"""

from __future__ import annotations

import math
import os
import random
import shlex
import signal
import threading
import time
import uuid
import warnings
from collections.abc import Mapping, Sequence
from datetime import timedelta
from pathlib import Path
from typing import Any

import cv2
import lightning as L
import numpy as np
import torch
import torch.distributed as dist
from lightning.fabric.plugins.io.torch_io import TorchCheckpointIO
from lightning.fabric.utilities.cloud_io import _is_local_file_protocol
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.loggers import WandbLogger
from torch import Tensor

from bev360.geometry.grid import REFERENCE_RANGES_M, BEVGrid
from bev360.viz import validation_picture


class BEVPictureLogger(L.Callback):
    """Renders the BEV pictures BEVLitModule returns from validation steps (``outputs["viz"]``).

    Each picture is ``bev360.viz.validation_picture`` (input | ground truth | P(vehicle) | TP/FP/FN, titled
    with the frame's stem and the step), written as a PNG under ``dirpath`` (default:
    ``<trainer.default_root_dir>/bev``) and sent to every W&B logger with ``log_image`` under the key
    ``val/bev``. Rank 0 only.

    The BEV axes are in metres of the module's output grid, ``pl_module.grid`` (BEVLitModule has one). Only a
    module without a ``grid`` attribute (or with ``grid=None``) falls back to a grid of the map's shape over
    the reference 100 m square (resolution 100 m / the larger side), with a warning once per callback.
    """

    def __init__(self, dirpath: str | Path | None = None) -> None:
        super().__init__()
        self.dirpath = Path(dirpath) if dirpath is not None else None
        #: Paths of the PNGs written so far, oldest first.
        self.paths: list[Path] = []
        self._warned_grid = False

    @property
    def last_path(self) -> Path | None:
        """The most recent picture, or None."""
        return self.paths[-1] if self.paths else None

    def _grid(self, pl_module: L.LightningModule, target: Tensor) -> BEVGrid:
        """``pl_module.grid``, or (none there) a grid of ``target``'s shape over the reference 100 m square."""
        grid = getattr(pl_module, "grid", None)
        if isinstance(grid, BEVGrid):
            return grid
        if grid is not None:
            raise TypeError(
                f"BEVPictureLogger: {type(pl_module).__name__}.grid is a {type(grid).__name__}, expected a "
                "bev360.geometry.grid.BEVGrid (the module's output grid)"
            )
        rows, cols = (int(n) for n in target.shape[-2:])
        fallback = BEVGrid(rows=rows, cols=cols, resolution=REFERENCE_RANGES_M[0] / max(rows, cols))
        if not self._warned_grid:
            self._warned_grid = True
            warnings.warn(
                f"BEVPictureLogger: {type(pl_module).__name__} has no grid attribute; the BEV pictures assume a "
                f"{rows}×{cols} grid at {fallback.resolution:g} m over the reference 100 m square",
                stacklevel=2,
            )
        return fallback

    def on_validation_batch_end(
        self,
        trainer: L.Trainer,
        pl_module: L.LightningModule,
        outputs: Any,
        batch: Any,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        """Write the picture of this step, if the module prepared one."""
        if not trainer.is_global_zero or not isinstance(outputs, Mapping) or "viz" not in outputs:
            return
        viz = outputs["viz"]
        stem = viz.get("stem", "")
        title = f"{stem} (step {trainer.global_step})" if stem else f"step {trainer.global_step}"
        grid = self._grid(pl_module, viz["target"])
        picture = validation_picture(viz["image"], viz["target"], viz["logits"], grid, title=title)
        dirpath = self.dirpath or Path(trainer.default_root_dir) / "bev"
        dirpath.mkdir(parents=True, exist_ok=True)
        path = dirpath / f"val_step{trainer.global_step:06d}_batch{batch_idx:04d}.png"
        if not cv2.imwrite(str(path), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR)):
            raise OSError(f"BEVPictureLogger could not write {path}; check callbacks.bev_picture.dirpath")
        self.paths.append(path)
        caption = f"{title}: input | ground truth | P(vehicle) | TP green, FP red, FN blue"
        for logger in trainer.loggers:
            if isinstance(logger, WandbLogger):
                logger.log_image(key="val/bev", images=[picture], step=trainer.global_step, caption=[caption])


class RNGStateCheckpoint(L.Callback):
    """Saves the Python, NumPy and torch (CPU and CUDA) RNG states in checkpoints and restores them on resume.

    Lightning restores model, optimizer, scheduler and loop state but not the generators, so without this the
    shuffled data order and any sampling (pillars, flips, dropout) after a resume would differ from an
    uninterrupted run. States are stored as tensors, so checkpoints still load with ``weights_only=True``.
    A mid-epoch resume composes with it: the train loader rebuilds its place in the epoch without drawing from
    these generators (``bev360.data.datamodule.BEVDataLoader``), so the next step's draws are the stored ones.

    Under several processes every rank's states are gathered into the checkpoint (``"ranks"``, one entry per
    global rank; the top-level keys are rank 0's, as in a single-process checkpoint) and each rank restores its
    own. A rank the checkpoint holds no state for (fewer processes saved it) keeps its stream and warns.
    """

    def state_dict(self) -> dict[str, Any]:
        """Current generator states; with several processes, every rank's (a collective call on all ranks)."""
        own = rng_state()
        world = dist.get_world_size() if _distributed() else 1
        if world == 1:
            return own
        # Lightning builds the checkpoint dict on every rank but only rank 0 writes it: gather to all.
        gathered: list[Any] = [None] * world
        dist.all_gather_object(gathered, own)
        return {**gathered[0], "ranks": gathered}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restore this rank's stored generator states (called by Lightning while it restores a checkpoint)."""
        rank = dist.get_rank() if _distributed() else 0
        ranks = state_dict.get("ranks")
        if ranks is not None and rank < len(ranks):
            set_rng_state(ranks[rank])
        elif rank == 0:
            set_rng_state(state_dict)
        else:
            # Rank 0's states here would make this rank's draws repeat rank 0's again.
            warnings.warn(
                f"RNGStateCheckpoint: the checkpoint holds no RNG state for rank {rank} (it was saved by "
                f"{len(ranks) if ranks else 1} process(es)); this rank keeps its own stream, so the resume is "
                "not exact",
                stacklevel=2,
            )
            return
        if ranks is not None and _distributed() and len(ranks) != dist.get_world_size():
            warnings.warn(
                f"RNGStateCheckpoint: checkpoint saved by {len(ranks)} processes, resumed on "
                f"{dist.get_world_size()}; the resume is not exact",
                stacklevel=2,
            )


class ResumableModelCheckpoint(ModelCheckpoint):
    """``ModelCheckpoint`` that also writes ``last.ckpt`` inside an epoch: every ``every_n_train_steps`` optimizer
    steps and/or every ``train_time_interval`` (seconds, or a timedelta) of training, so a killed run resumes
    from there (``ckpt_path=last``). Both None (the default): only the end-of-epoch checkpoints, as before.

    Unlike Lightning's own triggers of the same names, these only add resume points: the best-``monitor`` files are
    still chosen at the end of each validation, on fresh metrics (Lightning's replace the per-epoch save and, while
    the monitored value does not exist yet, i.e. all of the first epoch, wait for the next validation). A point is
    written only right after an optimizer step (never inside a gradient-accumulation window, whose gradients a
    checkpoint does not hold), and not on an epoch's last batch, whose end-of-epoch save follows.
    """

    def __init__(
        self,
        *args: Any,
        every_n_train_steps: int | None = None,
        train_time_interval: float | timedelta | None = None,
        **kwargs: Any,
    ) -> None:
        if every_n_train_steps is not None and (
            isinstance(every_n_train_steps, bool)
            or not isinstance(every_n_train_steps, int)
            or every_n_train_steps < 0
        ):
            raise ValueError(
                f"callbacks.model_checkpoint.every_n_train_steps={every_n_train_steps!r}: use a whole number of "
                "optimizer steps >= 1, or null (0 is null too) for end-of-epoch checkpoints only"
            )
        seconds = (
            train_time_interval.total_seconds()
            if isinstance(train_time_interval, timedelta)
            else train_time_interval
        )
        if seconds is not None and (
            isinstance(seconds, bool)
            or not isinstance(seconds, (int, float))
            or not math.isfinite(seconds)
            or seconds <= 0
        ):
            raise ValueError(
                f"callbacks.model_checkpoint.train_time_interval={train_time_interval!r}: use a number of seconds > 0, "
                "or null for no time-based resume points"
            )
        super().__init__(*args, **kwargs)
        #: Optimizer steps between mid-epoch ``last.ckpt`` writes (0: none).
        self.resume_every_n_steps = int(every_n_train_steps or 0)
        #: Seconds of training between mid-epoch ``last.ckpt`` writes (None: none).
        self.resume_interval_s = None if seconds is None else float(seconds)
        self._last_resume_time: float | None = None

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Start the clock of the time-based resume points."""
        super().on_train_start(trainer, pl_module)
        self._last_resume_time = time.monotonic()

    def on_train_batch_end(
        self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        """Write ``last.ckpt`` when a step or time resume point is due (see the class docstring)."""
        super().on_train_batch_end(trainer, pl_module, outputs, batch, batch_idx)
        due = self.resume_every_n_steps > 0 and trainer.global_step % self.resume_every_n_steps == 0
        if self.resume_interval_s is not None:
            started = self._last_resume_time
            elapsed = started is not None and time.monotonic() - started >= self.resume_interval_s
            # One decision for every rank (rank 0's clock), or the ranks would disagree about a collective save.
            due = bool(trainer.strategy.broadcast(elapsed)) or due
        stepped = (batch_idx + 1) % trainer.accumulate_grad_batches == 0
        last_batch = bool(getattr(trainer.fit_loop.epoch_loop.batch_progress, "is_last_batch", False))
        if not due or not stepped or last_batch or self._should_skip_saving_checkpoint(trainer):
            return
        self._save_last_checkpoint(trainer, self._monitor_candidates(trainer))
        self._last_resume_time = time.monotonic()


class AtomicCheckpointIO(TorchCheckpointIO):
    """Writes each local checkpoint to a temporary file in its own folder, fsyncs it and renames it over the target.

    Lightning's write (``cloud_io._atomic_save``) stages the file through fsspec in the system temporary folder and
    moves it into place: across file systems that move is a copy, which a killed process leaves half written, and
    nothing is fsynced. Here a crash or a full disk mid-write leaves the previous checkpoint as it was and no
    temporary file behind. Remote URLs keep Lightning's write.
    """

    def save_checkpoint(
        self, checkpoint: dict[str, Any], path: Any, storage_options: Any | None = None
    ) -> None:
        """``torch.save`` to ``.<name>.<pid>.<random>.tmp`` beside ``path``, fsync, ``os.replace``; removed on failure."""
        if storage_options is not None or not _is_local_file_protocol(path):
            super().save_checkpoint(checkpoint, path, storage_options)
            return
        target = Path(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(f".{target.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
        # O_EXCL: never write into another file; mode 0o666 less the umask, like any new file.
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        try:
            with os.fdopen(fd, "wb") as file:
                torch.save(checkpoint, file)
                file.flush()
                os.fsync(file.fileno())  # the bytes are on disk before the name points at them
            os.replace(tmp, target)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        _fsync_dir(target.parent)


def _fsync_dir(folder: Path) -> None:
    """Persist a rename in ``folder`` (POSIX: fsync the directory); a no-op where directories cannot be opened."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # some file systems refuse fsync on a directory; the rename itself has happened
    finally:
        os.close(fd)


class AtomicCheckpoints(L.Callback):
    """Makes the trainer write checkpoints through ``AtomicCheckpointIO`` (set up before anything is saved).

    A callback rather than a ``trainer.plugins`` entry so that it holds under every trainer config (``trainer=ddp``
    lists its own plugins); a checkpoint IO chosen explicitly (any other class) is left in place.
    """

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        """Swap Lightning's default ``TorchCheckpointIO`` for ``AtomicCheckpointIO``."""
        if type(trainer.strategy.checkpoint_io) is TorchCheckpointIO:
            trainer.strategy.checkpoint_io = AtomicCheckpointIO()


#: The signals that stop a fit at the next step boundary, after a resumable checkpoint is saved.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def interrupt_exit_status(signum: int) -> int:
    """The exit status of a run stopped by signal ``signum``: 128 + its number, as shells report it (130, 143)."""
    return 128 + int(signum)


class TrainingInterrupted(KeyboardInterrupt):
    """A fit stopped by SIGINT (Ctrl-C) or SIGTERM at a step boundary, after saving ``checkpoint`` (or nothing).

    A ``KeyboardInterrupt`` for what catches one (an Optuna study marks the trial failed and stops); ``hint`` is the
    one line ``python -m bev360.train`` prints, with the command that resumes the run, and ``exit_status`` its exit
    status (130 for SIGINT, 143 for SIGTERM).
    """

    def __init__(
        self,
        signum: int,
        step: int,
        checkpoint: str | None,
        training_done: bool = False,
        overrides: Sequence[str] | None = None,
    ) -> None:
        super().__init__(f"{signal.Signals(signum).name} at step {step}")
        self.signum = int(signum)
        self.step = int(step)
        self.checkpoint = checkpoint
        self.training_done = training_done
        #: The overrides the run was started with (set by ``bev360.train.train``; None: unknown).
        self.overrides = None if overrides is None else list(overrides)

    @property
    def exit_status(self) -> int:
        """128 + the signal's number."""
        return interrupt_exit_status(self.signum)

    @property
    def hint(self) -> str:
        """One line: where the run stopped, what was saved and the command that continues it."""
        name = signal.Signals(self.signum).name
        if self.checkpoint is None:
            again = self.command(resume=False)
            return f"interrupted by {name} before the first training step; nothing saved, start again with: {again}"
        if self.training_done:
            return (
                f"interrupted by {name} after the last training step ({self.step}, checkpoint: {self.checkpoint}), "
                f"before the test; nothing to resume, evaluate it with: python -m bev360.eval "
                f"ckpt_path={self.checkpoint}"
            )
        return (
            f"interrupted by {name} at step {self.step} (checkpoint: {self.checkpoint}); resume with: "
            f"{self.command(resume=True)}"
        )

    def command(self, resume: bool) -> str:
        """``python -m bev360.train`` with the run's overrides, shell-quoted; ``resume``: ``ckpt_path=last`` instead
        of any ``ckpt_path`` it had."""
        if self.overrides is None:
            args = ["<the same overrides>"]
        else:
            args = [
                shlex.quote(a) for a in self.overrides if not (resume and _override_key(a) == "ckpt_path")
            ]
        return " ".join(["python -m bev360.train", *args, *(["ckpt_path=last"] if resume else [])])


def _override_key(override: str) -> str:
    """The key a command-line override sets (``+a.b=1`` → ``a.b``)."""
    return override.partition("=")[0].lstrip("+~")


class StopRequested(BaseException):
    """Raised inside the fit to stop it; not a ``KeyboardInterrupt``, which Lightning turns into ``sys.exit(1)``.

    ``interrupted`` is the :class:`TrainingInterrupted` the caller of ``Trainer.fit`` raises in its place.
    """

    def __init__(self, interrupted: TrainingInterrupted) -> None:
        super().__init__(str(interrupted))
        self.interrupted = interrupted


class InterruptCheckpoint(L.Callback):
    """On SIGINT (Ctrl-C) or SIGTERM, finish the current optimizer step, save a resumable checkpoint, stop the fit.

    The signal only sets a flag; the fit stops at the next step boundary, where the state is whole: right after an
    optimizer step (never inside a gradient-accumulation window, whose gradients a checkpoint does not hold), or,
    on an epoch's last batch, after that epoch's validation. The checkpoint is the run's ``last.ckpt``, written by
    its ``ModelCheckpoint`` (``save_last``) through the trainer's checkpoint IO (atomic with
    :class:`AtomicCheckpoints`), else ``<default_root_dir>/checkpoints/last.ckpt``, so ``ckpt_path=last`` resumes
    it exactly, as from a mid-epoch resume point. The fit then raises :class:`StopRequested`, whose
    ``interrupted`` (a :class:`TrainingInterrupted`) the caller raises in its place.

    A second Ctrl-C stops at once, without saving (Lightning's own interrupt: exit status 1). Both are caught from
    the sanity check (or the start of training) on, SIGTERM in place of Lightning's handler, whose stop would exit 0
    and save nothing; after training the previous handlers are back. With several processes a signal on any rank stops all of them at the
    same step. ``resumed_from`` names the checkpoint a fit resumed (path and global step), for the run record.
    """

    def __init__(self) -> None:
        super().__init__()
        #: The signal received and not acted on yet (None: none).
        self.requested: int | None = None
        #: ``{"checkpoint": path, "global_step": n}`` of the checkpoint this fit resumed, else None.
        self.resumed_from: dict[str, Any] | None = None
        self._previous: dict[int, Any] = {}

    # --------------------------------------------------------------------------------------------- signals
    def _install(self, *signums: int) -> None:
        if threading.current_thread() is not threading.main_thread():
            return  # Python delivers signals to the main thread only; a fit elsewhere keeps the defaults
        for signum in signums:
            if signum not in self._previous:
                self._previous[signum] = signal.getsignal(signum)
                signal.signal(signum, self._on_signal)

    def _restore(self) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler if handler is not None else signal.SIG_DFL)
        self._previous = {}

    def _on_signal(self, signum: int, frame: Any) -> None:
        if self.requested is not None:
            if signum == signal.SIGINT:  # asked twice: stop now, the previous resume point stays
                self._restore()
                raise KeyboardInterrupt
            return
        self.requested = signum
        # os.write, not print: a handler may run in the middle of another print
        os.write(
            2,
            f"\n{signal.Signals(signum).name}: stopping after the current step to save a checkpoint "
            "(Ctrl-C again stops at once, without saving)\n".encode(),
        )

    def _stop_wanted(self, trainer: L.Trainer) -> bool:
        wanted = self.requested is not None
        # one decision for every rank, or they would disagree about a collective save
        if trainer.world_size > 1:
            wanted = bool(trainer.strategy.reduce_boolean_decision(wanted, all=False))
        return wanted

    # ----------------------------------------------------------------------------------------------- hooks
    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Forget any earlier request."""
        self.requested = None

    def on_sanity_check_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Catch both signals from here on, in place of Lightning's SIGTERM handler (installed after
        ``on_fit_start``, and put back with the handlers it found when the fit ends)."""
        self._install(*STOP_SIGNALS)

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Catch SIGTERM too; stop (nothing to save) if a signal came before the first step."""
        self._install(*STOP_SIGNALS)
        if self._stop_wanted(trainer):
            self._stop(trainer, save=trainer.global_step > 0)

    def on_train_batch_end(
        self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        """Stop after a whole optimizer step; on the epoch's last batch, wait for its validation."""
        if not self._stop_wanted(trainer):
            return
        stepped = (batch_idx + 1) % trainer.accumulate_grad_batches == 0
        last_batch = bool(getattr(trainer.fit_loop.epoch_loop.batch_progress, "is_last_batch", False))
        if stepped and not last_batch:
            self._stop(trainer, save=True)

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Stop at the end of an epoch (its validation done), unless it is the last: then at the end of training."""
        if self._stop_wanted(trainer) and not _last_epoch(trainer):
            self._stop(trainer, save=True)

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Give the signals back; a signal during the last epoch's end stops the run before its test."""
        self._restore()
        if self._stop_wanted(trainer):
            self._stop(trainer, save=True, training_done=True)

    def on_exception(
        self, trainer: L.Trainer, pl_module: L.LightningModule, exception: BaseException
    ) -> None:
        """Give the signals back."""
        self._restore()

    def teardown(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        """Give the signals back."""
        self._restore()

    def on_load_checkpoint(
        self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict[str, Any]
    ) -> None:
        """Remember which checkpoint a fit resumes (a test's checkpoint is not a resume)."""
        if trainer.state.fn == "fit":
            self.resumed_from = {
                "checkpoint": str(trainer.ckpt_path) if trainer.ckpt_path is not None else None,
                "global_step": int(checkpoint.get("global_step", 0)),
            }

    # ------------------------------------------------------------------------------------------------ stop
    def _stop(self, trainer: L.Trainer, save: bool, training_done: bool = False) -> None:
        signum = self.requested or signal.SIGTERM  # a rank told by another rank received nothing itself
        self.requested = None
        self._restore()
        checkpoint = self._save(trainer) if save else None
        raise StopRequested(
            TrainingInterrupted(signum, trainer.global_step, checkpoint, training_done=training_done)
        )

    def _save(self, trainer: L.Trainer) -> str:
        """Write the resume point: the ModelCheckpoint's ``last.ckpt`` if it keeps one, else our own."""
        for callback in trainer.checkpoint_callbacks:
            if isinstance(callback, ModelCheckpoint) and callback.save_last and callback.dirpath is not None:
                callback._save_last_checkpoint(trainer, callback._monitor_candidates(trainer))
                return str(callback.last_model_path)
        path = Path(trainer.default_root_dir) / "checkpoints" / f"{ModelCheckpoint.CHECKPOINT_NAME_LAST}.ckpt"
        trainer.save_checkpoint(path)
        return str(path)


def _last_epoch(trainer: L.Trainer) -> bool:
    """Whether the epoch ending now is the fit's last (max_epochs or max_steps reached)."""
    max_epochs = trainer.max_epochs
    max_steps = trainer.max_steps
    if max_steps is not None and max_steps >= 0 and trainer.global_step >= max_steps:
        return True
    return max_epochs is not None and max_epochs >= 0 and trainer.current_epoch + 1 >= max_epochs


def training_progress(checkpoint: Mapping[str, Any]) -> tuple[int, int]:
    """(whole epochs, optimizer steps) a Lightning training checkpoint has done.

    An epoch counts once all its batches are done (``is_last_batch``), also when the checkpoint was written at its
    end before the loop marked it completed (at validation end or ``on_train_epoch_end``).
    """
    step = int(checkpoint.get("global_step", 0) or 0)
    loops = checkpoint.get("loops")
    fit = loops.get("fit_loop") if isinstance(loops, Mapping) else None
    if not isinstance(fit, Mapping):
        return int(checkpoint.get("epoch", 0) or 0), step
    current = (fit.get("epoch_progress") or {}).get("current") or {}
    completed = int(current.get("completed", checkpoint.get("epoch", 0)) or 0)
    ready = int(current.get("ready", completed) or 0)
    last_batch = bool((fit.get("epoch_loop.batch_progress") or {}).get("is_last_batch", False))
    return completed + (1 if last_batch and ready > completed else 0), step


def _distributed() -> bool:
    return dist.is_available() and dist.is_initialized()


def rng_state() -> dict[str, Any]:
    """The Python, legacy NumPy, torch CPU and (if initialised) CUDA generator states, as tensors and plain values."""
    # The legacy global NumPy generator is the one seed_everything seeds and libraries draw from.
    version, mt, gauss = random.getstate()
    np_name, np_keys, np_pos, np_has_gauss, np_gauss = np.random.get_state()  # noqa: NPY002
    state: dict[str, Any] = {
        "python": {"version": version, "mt": torch.tensor(mt, dtype=torch.int64), "gauss": gauss},
        "numpy": {
            "name": str(np_name),
            "keys": torch.from_numpy(np.asarray(np_keys, dtype=np.int64)),
            "pos": int(np_pos),
            "has_gauss": int(np_has_gauss),
            "gauss": float(np_gauss),
        },
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore states written by ``rng_state`` (missing parts are left as they are)."""
    py = state.get("python")
    if py is not None:
        random.setstate((py["version"], tuple(int(x) for x in py["mt"].tolist()), py["gauss"]))
    npy = state.get("numpy")
    if npy is not None:
        keys = npy["keys"].numpy().astype(np.uint32)
        np.random.set_state((npy["name"], keys, npy["pos"], npy["has_gauss"], npy["gauss"]))  # noqa: NPY002
    if state.get("torch") is not None:
        torch.set_rng_state(state["torch"])
    cuda = state.get("cuda")
    if cuda is not None and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(cuda)


def rank_seed(seed: int, rank: int) -> int:
    """A 32-bit seed for global rank ``rank`` of a run seeded with ``seed``; rank 0 keeps ``seed``."""
    if rank == 0:
        return int(seed)
    # SeedSequence mixes (seed, rank) into well-separated streams; seed + rank would overlap runs seeded s, s+1.
    return int(np.random.SeedSequence([int(seed) % 2**64, int(rank)]).generate_state(1, dtype=np.uint32)[0])


def offset_rng_by_rank(rank: int, seed: int | None = None) -> int | None:
    """Reseed Python, NumPy and torch (CPU and every CUDA device) for global rank ``rank`` > 0; rank 0 is untouched.

    Every rank of a run is seeded alike (``seed_everything``), so without this all ranks draw the same flips and
    pillars. ``seed`` defaults to the run's ``PL_GLOBAL_SEED`` (else ``torch.initial_seed()``). The environment is
    left alone: Lightning's DistributedSampler shuffles with ``PL_GLOBAL_SEED`` and needs the same value on every
    rank. Returns the seed applied, or None for rank 0.
    """
    if rank == 0:
        return None
    if seed is None:
        env = os.environ.get("PL_GLOBAL_SEED")
        seed = int(env) if env is not None else torch.initial_seed()
    derived = rank_seed(seed, rank)
    random.seed(derived)
    np.random.seed(derived)  # noqa: NPY002
    torch.manual_seed(derived)  # also seeds every CUDA device
    return derived


def relax_determinism() -> bool:
    """Make ``torch.use_deterministic_algorithms(True)`` warn-only; True when it was strict and is now warn-only.

    On CUDA the backward passes of ``grid_sample`` and bilinear ``interpolate`` (used by every model here) have no
    deterministic kernel, so strict mode raises at the first backward. Warn-only still picks the deterministic
    kernel of every op that has one (all ops on CPU do, so CPU runs stay bit-exact) and warns for the others.
    """
    if (
        torch.are_deterministic_algorithms_enabled()
        and not torch.is_deterministic_algorithms_warn_only_enabled()
    ):
        torch.use_deterministic_algorithms(True, warn_only=True)
        return True
    return False


#: Values of ``float32_matmul_precision`` (``torch.set_float32_matmul_precision``); null leaves torch's setting.
FLOAT32_MATMUL_PRECISIONS = ("highest", "high", "medium")


def apply_float32_matmul_precision(value: str | None) -> str | None:
    """``torch.set_float32_matmul_precision(value)`` unless None: "high"/"medium" allow TF32 matmuls on CUDA."""
    if value is None:
        return None
    if value not in FLOAT32_MATMUL_PRECISIONS:
        raise ValueError(
            f"float32_matmul_precision={value!r}: use null or one of {list(FLOAT32_MATMUL_PRECISIONS)}"
        )
    torch.set_float32_matmul_precision(value)
    return value
