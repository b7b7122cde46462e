"""An Optuna study as a Hydra Sweeper, configured under ``hydra.sweeper`` as hydra-optuna-sweeper users know it.

Keys: ``study_name``, ``storage`` (null: ``sqlite:///<paths.log_dir>/optuna/<study>.db``; ``journal:<file>`` for
several workers on one machine; a PostgreSQL URL for several machines), ``direction``, ``n_trials`` (the **total**
number of finished — complete or pruned — trials the study should hold: rerunning the same command resumes the
study and runs only what is missing), ``sampler`` and ``pruner`` (``_target_`` nodes of ``optuna.samplers`` /
``optuna.pruners``; a sampler ``seed`` s gives trial n the seed s + n, so its draw does not depend on resumes or
workers), ``params`` (Hydra sweep syntax, see ``bev360.study.space``), and ours: ``enqueue`` (points run first, once
per study; a point whose trial failed runs again on resume), ``workers`` (K processes on this machine sharing the
storage), ``timeout`` (seconds after which no new trial starts), ``max_failures`` (failed trials in one call before
the sweep stops with an error; null: n_trials).

Each trial is one Hydra job launched by the configured launcher (the local one by default) into
``hydra.sweep.dir/hydra.sweep.subdir`` — ``<log_dir>/optuna/<study>/trial_<n>`` in ``conf/hparams_search`` — and
returns the task's ``optimized_metric``. A trial that raises is recorded FAIL with its error and the study goes on;
one the pruner stops (``bev360.study.pruning.TrialPruning``) is PRUNED; the headline numbers of its run record
(``metrics.json``) become its user attributes.
"""

from __future__ import annotations

import logging
import math
import os
import subprocess
import sys
import time
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

from hydra.core.plugins import Plugins
from hydra.plugins.sweeper import Sweeper
from hydra.types import HydraContext, TaskFunction
from omegaconf import DictConfig, OmegaConf

log = logging.getLogger(__name__)


class SweepError(RuntimeError):
    """The sweep could not reach its target; the message says why and how to continue."""


class OptunaSweeper(Sweeper):
    """Runs an Optuna study whose trials are Hydra jobs of the task (``bev360.train``)."""

    def __init__(
        self,
        study_name: str,
        storage: str | None,
        direction: Literal["maximize", "minimize"],
        n_trials: int,
        sampler: Any,
        pruner: Any,
        params: Mapping[str, Any] | None,
        enqueue: Sequence[Any],
        workers: int,
        timeout: float | None,
        max_failures: int | None,
        worker: bool,
    ) -> None:
        if direction not in ("maximize", "minimize"):
            raise ValueError(f"hydra.sweeper.direction must be maximize or minimize, got {direction!r}")
        for key, value, low in (("n_trials", n_trials, 1), ("workers", workers, 1)):
            if value < low:
                raise ValueError(f"hydra.sweeper.{key} must be >= {low}, got {value}")
        if max_failures is not None and max_failures < 1:
            raise ValueError(f"hydra.sweeper.max_failures must be >= 1 or null, got {max_failures}")
        self.study_name, self.storage, self.direction = study_name, storage, direction
        self.n_trials, self.workers, self.worker = n_trials, workers, worker
        self.timeout, self.max_failures = timeout, max_failures
        self.sampler_cfg, self.pruner_cfg = sampler, pruner
        self.params = dict(params or {})
        self.enqueue = list(enqueue or [])
        self.config: DictConfig | None = None
        self.launcher: Any = None
        self.hydra_context: HydraContext | None = None

    def setup(self, *, hydra_context: HydraContext, task_function: TaskFunction, config: DictConfig) -> None:
        """Keep the master config and build the launcher that runs each trial's job."""
        from hydra.core.hydra_config import HydraConfig

        self.config = config
        self.hydra_context = hydra_context
        # Hydra's multirun does not register the master config, but ${hydra:runtime.cwd} (paths.root_dir, hence
        # hydra.sweep.dir and the default storage) needs it.
        HydraConfig.instance().set_config(config)
        self.launcher = Plugins.instance().instantiate_launcher(
            hydra_context=hydra_context, task_function=task_function, config=config
        )

    # ------------------------------------------------------------------ the pieces a sweep is made of
    def _storage_url(self) -> str:
        from bev360.study import default_storage

        assert self.config is not None
        return self.storage or default_storage(str(self.config.paths.log_dir), self.study_name)

    def _sampler(self, trial_number: int | None = None) -> Any:
        import optuna
        from hydra.utils import instantiate

        node = self.sampler_cfg
        kwargs: dict[str, Any] = {}
        seed = node.get("seed") if node is not None else None
        if trial_number is not None and seed is not None:
            kwargs["seed"] = int(seed) + trial_number
        sampler = instantiate(node, **kwargs) if node is not None else optuna.samplers.TPESampler()
        if not isinstance(sampler, optuna.samplers.BaseSampler):
            raise TypeError(f"hydra.sweeper.sampler built a {type(sampler).__name__}, not an optuna sampler")
        if isinstance(sampler, optuna.samplers.GridSampler):
            raise ValueError(
                "hydra.sweeper.sampler: use a plain Hydra multirun (sweeps/gamma_grid.yaml) for grids"
            )
        return sampler

    def _pruner(self) -> Any:
        import optuna
        from hydra.utils import instantiate

        if self.pruner_cfg is None:
            return optuna.pruners.NopPruner()
        pruner = instantiate(self.pruner_cfg)
        if not isinstance(pruner, optuna.pruners.BasePruner):
            raise TypeError(f"hydra.sweeper.pruner built a {type(pruner).__name__}, not an optuna pruner")
        return pruner

    def _open_study(self, fixed: Sequence[str], enqueue: Sequence[Mapping[str, Any]]) -> Any:
        """Create or load the study (``load_if_exists``); refuses a stored study of the other direction."""
        import optuna

        from bev360.study import enqueue_missing, open_storage

        url = self._storage_url()
        storage = open_storage(url, workers=1 if self.worker else self.workers)
        study = optuna.create_study(
            study_name=self.study_name,
            storage=storage,
            sampler=self._sampler(),
            pruner=self._pruner(),
            direction=self.direction,
            load_if_exists=True,
        )
        stored = study.direction.name.lower()
        if stored != self.direction:
            raise ValueError(
                f"study {self.study_name!r} in {url} was created to {stored}, hydra.sweeper.direction says "
                f"{self.direction}; use another hydra.sweeper.study_name"
            )
        enqueue_missing(study, enqueue)
        if "overrides" not in study.user_attrs:
            study.set_user_attr("overrides", list(fixed))
        elif list(study.user_attrs["overrides"]) != list(fixed):
            log.warning(
                f"study {self.study_name!r} was started with overrides {study.user_attrs['overrides']}, this call "
                f"uses {list(fixed)}: its trials are not comparable"
            )
        return study

    # ------------------------------------------------------------------ sweep
    def sweep(self, arguments: list[str]) -> list[dict[str, Any]]:
        """Run trials until the study holds ``n_trials`` finished ones (or timeout / too many failures)."""
        from bev360.study import SearchSpace, finished_trials, print_study

        space = SearchSpace.parse(self.params, arguments)
        enqueue = [space.check_point(p, f"hydra.sweeper.enqueue[{i}]") for i, p in enumerate(self.enqueue)]
        study = self._open_study(space.fixed, enqueue)
        if self.workers > 1 and not self.worker:
            self._run_workers()
            study = self._open_study(space.fixed, ())
        else:
            self._run_trials(study, space)
        if not self.worker:
            assert self.config is not None
            print_study(study, self._storage_url(), str(self.config.get("optimized_metric")))
        done = len(finished_trials(study))
        running = len([t for t in study.get_trials(deepcopy=False) if t.state.name == "RUNNING"])
        if done + running < self.n_trials and self.timeout is None:
            raise SweepError(
                f"study {self.study_name!r} holds {done} of {self.n_trials} finished trials after "
                f"{self._failure_budget()} failed ones in this call; fix the cause (see the trials' errors above) "
                "and rerun the same command to continue"
            )
        return [{"trial": t.number, "state": t.state.name, "value": t.value} for t in finished_trials(study)]

    def _failure_budget(self) -> int:
        return self.max_failures if self.max_failures is not None else self.n_trials

    def _run_trials(self, study: Any, space: Any) -> None:
        import optuna
        from optuna.trial import TrialState

        from bev360.study import FINISHED, fail_dead_local_trials

        start, failures = time.monotonic(), 0
        while True:
            fail_dead_local_trials(study)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
                optuna.storages.fail_stale_trials(study)
            busy = len(study.get_trials(deepcopy=False, states=(*FINISHED, TrialState.RUNNING)))
            if busy >= self.n_trials:
                return
            if self.timeout is not None and time.monotonic() - start >= self.timeout:
                log.info(
                    f"timeout of {self.timeout:.0f} s reached; rerun the same command to continue the study"
                )
                return
            if failures >= self._failure_budget():
                log.error(f"{failures} trials failed in this call (hydra.sweeper.max_failures); stopping")
                return
            outcome = self._run_one(study, space)
            if outcome == "surplus":
                return
            failures += outcome == "fail"

    def _run_one(self, study: Any, space: Any) -> str:
        """Ask, launch and tell one trial; returns its outcome: complete, pruned, fail or surplus."""
        import optuna
        from optuna.trial import TrialState

        from bev360.record import METRICS_FILE, SCORE_FIELDS, read_record
        from bev360.study import FINISHED, worker_tag
        from bev360.study.pruning import active_trial

        trial = study.ask()
        trial.set_user_attr("worker", worker_tag())
        ahead = [
            t
            for t in study.get_trials(deepcopy=False, states=(*FINISHED, TrialState.RUNNING))
            if t.number < trial.number
        ]
        if len(ahead) >= self.n_trials:
            # Another worker started the last trial the study needed first.
            trial.set_user_attr(
                "error", f"surplus: {len(ahead)} finished or running trials (target {self.n_trials})"
            )
            study.tell(trial, state=TrialState.FAIL)
            return "surplus"
        # Reseeding per trial number makes trial n's draw independent of resumes and worker interleaving.
        study.sampler = self._sampler(trial_number=trial.number)
        values = space.suggest(trial)
        overrides = [*space.fixed, *space.overrides(values)]
        try:
            with active_trial(trial):
                ret = self.launcher.launch([overrides], initial_job_idx=trial.number)[0]
        except BaseException as err:  # Ctrl-C (Lightning answers it with SystemExit) or a launcher fault
            trial.set_user_attr("error", f"interrupted ({type(err).__name__})")
            study.tell(trial, state=TrialState.FAIL)
            if isinstance(err, Exception):
                raise
            raise KeyboardInterrupt from err
        run_dir = Path(str(ret.hydra_cfg.hydra.runtime.output_dir)) if ret.hydra_cfg is not None else None
        if run_dir is not None:
            trial.set_user_attr("run_dir", str(run_dir))
        error = ret._return_value if ret.status.name == "FAILED" else None  # JobReturn re-raises it on access
        if isinstance(error, optuna.TrialPruned):
            study.tell(trial, state=TrialState.PRUNED)
            return "pruned"
        value = None if error is not None else ret.return_value
        if error is None and (value is None or not math.isfinite(float(value))):
            error = ValueError(
                f"the task returned {value!r}, not a finite objective: set optimized_metric to a logged metric"
            )
        if error is not None:
            trial.set_user_attr("error", f"{type(error).__name__}: {error}"[:2000])
            study.tell(trial, state=TrialState.FAIL)
            return "fail"
        if run_dir is not None and (run_dir / METRICS_FILE).is_file():
            try:
                for key, val in (
                    read_record(run_dir / METRICS_FILE).headline((*SCORE_FIELDS, "stage")).items()
                ):
                    trial.set_user_attr(key, val)
            except ValueError as err:  # the run finished and returned its objective: keep the trial, say why
                trial.set_user_attr("record_error", str(err)[:2000])
        assert value is not None  # checked with the error above
        study.tell(trial, float(value))
        return "complete"

    # ------------------------------------------------------------------ K workers on one machine
    def _run_workers(self) -> None:
        assert self.config is not None
        study_dir = Path(str(self.config.hydra.sweep.dir))
        study_dir.mkdir(parents=True, exist_ok=True)
        self._prepare_data()
        procs = []
        for index in range(self.workers):
            log_path = study_dir / f"worker_{index}.log"
            with open(log_path, "ab") as out:
                cmd = self._worker_command()
                procs.append(
                    (
                        index,
                        log_path,
                        subprocess.Popen(
                            cmd, stdout=out, stderr=subprocess.STDOUT, env=self._worker_env(index)
                        ),
                    )
                )
        log.info(f"{self.workers} workers started; logs: {study_dir}/worker_<i>.log")
        crashed = [(i, p) for i, p, proc in procs if proc.wait() != 0]
        if crashed:
            raise SweepError(
                f"sweep worker(s) {[i for i, _ in crashed]} exited with an error; see {[str(p) for _, p in crashed]}"
            )

    def _worker_command(self) -> list[str]:
        assert self.config is not None
        spec = getattr(sys.modules.get("__main__"), "__spec__", None)
        if spec is None or not spec.name:
            raise SweepError(
                "hydra.sweeper.workers > 1 starts the same command again: run it as `python -m bev360.train ...`"
            )
        module = spec.name.removesuffix(".__main__")
        task = _override_list(self.config.hydra.overrides.task)
        hydra = [
            o
            for o in _override_list(self.config.hydra.overrides.hydra)
            if not o.startswith(("hydra.sweeper.workers=", "hydra.sweeper.worker="))
        ]
        return [
            sys.executable,
            "-m",
            module,
            "--multirun",
            *task,
            *hydra,
            "hydra.sweeper.workers=1",
            "hydra.sweeper.worker=true",
        ]

    def _worker_env(self, index: int) -> dict[str, str]:
        env = dict(os.environ)
        # Share the CPU instead of oversubscribing it K times over.
        env.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // self.workers)))
        gpus = _cuda_device_count()
        if gpus > 1 and "CUDA_VISIBLE_DEVICES" not in os.environ:
            env["CUDA_VISIBLE_DEVICES"] = str(index % gpus)
        return env

    def _prepare_data(self) -> None:
        """Prepare the data once (e.g. generate the synthetic set), so K first trials do not all write it."""
        from hydra.utils import instantiate

        assert self.config is not None
        if self.config.get("data") is None:
            return
        datamodule = instantiate(self.config.data)
        if hasattr(datamodule, "prepare_data"):
            datamodule.prepare_data()


def _cuda_device_count() -> int:
    import torch

    return torch.cuda.device_count() if torch.cuda.is_available() else 0


def _override_list(node: Any) -> list[str]:
    """A ``hydra.overrides.*`` list node as a plain list of override strings."""
    items = OmegaConf.to_container(node)
    assert isinstance(items, list)
    return items
