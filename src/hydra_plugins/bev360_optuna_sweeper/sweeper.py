"""An Optuna study as a Hydra Sweeper, configured under ``hydra.sweeper`` as hydra-optuna-sweeper users know it.

Keys: ``study_name``, ``storage`` (null: ``sqlite:///<paths.log_dir>/optuna/<study>.db``; ``journal:<file>`` for
several workers on one machine; a PostgreSQL URL for several machines), ``direction``, ``n_trials`` (the **total**
number of finished — complete or pruned — trials the study should hold: rerunning the same command resumes the
study and runs only what is missing), ``sampler`` and ``pruner`` (``_target_`` nodes of ``optuna.samplers`` /
``optuna.pruners``; a sampler ``seed`` s gives trial n the seed s + n, so its draw does not depend on resumes or
workers), ``params`` (Hydra sweep syntax, see ``bev360.study.space``), and ours: ``enqueue`` (points run first, once
per study; a point whose trial failed runs again on resume), ``workers`` (K processes on this machine sharing the
storage), ``timeout`` (seconds after which no new trial starts), ``max_failures`` (failed trials in one call before
the sweep stops with an error; null: n_trials), ``heartbeat_interval`` / ``grace_period`` (database storages: a
RUNNING trial silent for the grace period is failed), ``max_retry`` (times a trial whose worker died is queued
again), ``storage_timeout`` (seconds to wait for a locked SQLite file), ``seeds`` (null: one job per trial; a list
of seeds: one job per seed, ``seed=<s>`` in ``<subdir>/seed_<s>``, Optuna told the mean objective, each seed's
result kept in the trial's ``seed_results`` with the means and ``<name>_std`` as attributes; a failed seed fails
the trial; the pruner sees the first seed's job only, the later ones run without the ``TrialPruning`` callback).

A worker that dies mid-trial is noticed by what it held: on a file storage (journal, SQLite) an exclusive lock on
its lease file beside the storage (``bev360.study.WorkerLease``), which the kernel drops with the process; on a
database, its heartbeats stopping. Either way the trial is failed and a copy with the same parameters is queued,
which the next worker (or a rerun) picks up; a worker with nothing left to start waits for the running trials of
the others. A storage that cannot be read (corrupt, locked, unreachable) stops the sweep with a one-line error that
names it and exit status 2. Storage URLs are shown with the password masked, and the K worker processes receive
the URL through the environment (:data:`bev360.study.trials.STORAGE_ENV`), never on their command line.

Each trial is one Hydra job launched by the configured launcher (the local one by default) into
``hydra.sweep.dir/hydra.sweep.subdir`` — ``<log_dir>/optuna/<study>/trial_<n>`` in ``conf/hparams_search`` — and
returns the task's ``optimized_metric``. A trial that raises is recorded FAIL with its error and the study goes on;
one the pruner stops (``bev360.study.pruning.TrialPruning``) is PRUNED; the headline numbers of its run record
(``metrics.json``) become its user attributes. Under a submitit launcher each job is its own process (a local
process or a SLURM job): around each launch the sweeper exports the storage URL and ``<study>:<trial number>``
(``bev360.study.trials.STORAGE_ENV`` / ``TRIAL_ENV``), through which the job's pruning callback reports to its
trial in the storage. A job that dies without returning (killed, out of memory, its node lost: submitit's
``UncompletedJobError`` / ``FailedJobError``) is recorded FAIL with submitit's error and counts towards
``max_failures``, like a trial that raised; a launcher that cannot submit at all stops the sweep.
"""

from __future__ import annotations

import logging
import math
import os
import re
import subprocess
import sys
import time
import warnings
from collections import Counter
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from hydra.core.plugins import Plugins
from hydra.plugins.sweeper import Sweeper
from hydra.types import HydraContext, TaskFunction
from omegaconf import DictConfig, OmegaConf

from bev360.registry import check_targets

if TYPE_CHECKING:
    from bev360.study.trials import JobResult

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
        heartbeat_interval: int = 30,
        grace_period: int = 120,
        max_retry: int = 3,
        storage_timeout: float = 60.0,
        seeds: Sequence[int] | None = None,
    ) -> None:
        if direction not in ("maximize", "minimize"):
            raise ValueError(f"hydra.sweeper.direction must be maximize or minimize, got {direction!r}")
        for key, value, low in (
            ("n_trials", n_trials, 1),
            ("workers", workers, 1),
            ("heartbeat_interval", heartbeat_interval, 1),
            ("grace_period", grace_period, 1),
            ("max_retry", max_retry, 0),
        ):
            if value < low:
                raise ValueError(f"hydra.sweeper.{key} must be >= {low}, got {value}")
        if max_failures is not None and max_failures < 1:
            raise ValueError(f"hydra.sweeper.max_failures must be >= 1 or null, got {max_failures}")
        self.study_name, self.storage, self.direction = study_name, storage, direction
        self.n_trials, self.workers, self.worker = n_trials, workers, worker
        self.timeout, self.max_failures = timeout, max_failures
        if storage_timeout <= 0:
            raise ValueError(f"hydra.sweeper.storage_timeout must be > 0 seconds, got {storage_timeout}")
        self.heartbeat_interval, self.grace_period = heartbeat_interval, grace_period
        self.max_retry, self.storage_timeout = max_retry, storage_timeout
        self.sampler_cfg, self.pruner_cfg = sampler, pruner
        self.seeds = _checked_seeds(seeds)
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
        from bev360.study.trials import STORAGE_ENV

        assert self.config is not None
        if self.worker and os.environ.get(STORAGE_ENV):
            return os.environ[STORAGE_ENV]  # what the parent sweep opened, kept off the command line
        return self.storage or default_storage(str(self.config.paths.log_dir), self.study_name)

    def _open_storage(self) -> Any:
        from bev360.study import open_storage, requeue_callback

        return open_storage(
            self._storage_url(),
            workers=1 if self.worker else self.workers,
            timeout=self.storage_timeout,
            heartbeat_interval=self.heartbeat_interval,
            grace_period=self.grace_period,
            stale_trial_callback=requeue_callback(self.max_retry),
        )

    def _sampler(self, trial_number: int | None = None) -> Any:
        import optuna
        from hydra.utils import instantiate

        node = self.sampler_cfg
        kwargs: dict[str, Any] = {}
        seed = node.get("seed") if node is not None else None
        if trial_number is not None and seed is not None:
            kwargs["seed"] = int(seed) + trial_number
        if node is not None:
            check_targets(node, source="hydra.sweeper.sampler")
        sampler = instantiate(node, **kwargs) if node is not None else optuna.samplers.TPESampler()
        if not isinstance(sampler, optuna.samplers.BaseSampler):
            raise TypeError(f"hydra.sweeper.sampler built a {type(sampler).__name__}, not an optuna sampler")
        if isinstance(sampler, optuna.samplers.GridSampler):
            raise ValueError(
                "hydra.sweeper.sampler: use a plain Hydra multirun (sweeps/gamma_grid.yaml) for grids"
            )
        return sampler

    def _pruner(self) -> Any:
        from bev360.study.pruning import build_pruner

        return build_pruner(self.pruner_cfg, source="hydra.sweeper.pruner")

    def _open_study(self, fixed: Sequence[str], enqueue: Sequence[Mapping[str, Any]]) -> Any:
        """Create or load the study (``load_if_exists``); refuses a stored study of the other direction."""
        import optuna

        from bev360.study import display_url, enqueue_missing

        url = self._storage_url()
        storage = self._open_storage()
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
                f"study {self.study_name!r} in {display_url(url)} was created to {stored}, "
                f"hydra.sweeper.direction says {self.direction}; use another hydra.sweeper.study_name"
            )
        enqueue_missing(study, enqueue)
        if "seeds" not in study.user_attrs:
            study.set_user_attr("seeds", self.seeds)
        elif study.user_attrs["seeds"] != self.seeds:
            log.warning(
                f"study {self.study_name!r} was started with hydra.sweeper.seeds={study.user_attrs['seeds']}, "
                f"this call uses {self.seeds}: its trials' values are means over other seeds"
            )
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
        """Run trials until the study holds ``n_trials`` finished ones (or timeout / too many failures).

        A storage that cannot be read, or a search space that names no key of the config, ends the process with its
        error on stderr and exit status 2.
        """
        from bev360.errors import UserError
        from bev360.study import StorageError, storage_errors

        try:
            with storage_errors(self._storage_url()):
                return self._sweep(arguments)
        except (StorageError, UserError) as err:
            # Bad input, not a bug: one line that names the storage or key, no traceback (Hydra would print one).
            print(f"error: {err}", file=sys.stderr, flush=True)
            raise SystemExit(2) from None

    def _sweep(self, arguments: list[str]) -> list[dict[str, Any]]:
        from bev360.study import SearchSpace, check_keys, finished_trials, print_study

        space = SearchSpace.parse(self.params, arguments)
        assert self.config is not None
        check_keys(self.params, arguments, self.config)  # before the study (and its storage) exists
        enqueue = [space.check_point(p, f"hydra.sweeper.enqueue[{i}]") for i, p in enumerate(self.enqueue)]
        if self.seeds is not None:
            self._check_seeds(space)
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
        states = Counter(t.state.name for t in study.get_trials(deepcopy=False))
        # A worker's view is a snapshot while the other workers go on (one may be between a failed trial and its
        # next): only the process that started the workers, or a single process, judges the study once it is done.
        if done + states["RUNNING"] < self.n_trials and self.timeout is None and not self.worker:
            raise SweepError(
                f"study {self.study_name!r} holds {done} of {self.n_trials} finished trials "
                f"({', '.join(f'{n} {k}' for k, n in sorted(states.items()))}) after this call; fix the cause "
                "(see the trials' errors above) and rerun the same command to continue"
            )
        return [{"trial": t.number, "state": t.state.name, "value": t.value} for t in finished_trials(study)]

    def _check_seeds(self, space: Any) -> None:
        """Refuse a seed set twice (searched or fixed, and by ``hydra.sweeper.seeds``); say how pruning works."""
        assert self.seeds is not None
        fixed = [o for o in space.fixed if o.lstrip("+~").partition("=")[0] == "seed"]
        if "seed" in space.distributions or fixed:
            how = (
                "searched by hydra.sweeper.params"
                if "seed" in space.distributions
                else f"fixed by {fixed[0]}"
            )
            raise ValueError(
                f"`seed` is {how} and hydra.sweeper.seeds={self.seeds} runs every trial once per seed: "
                "drop one of them"
            )
        if len(self.seeds) > 1 and self.pruner_cfg is not None and self.config is not None:
            log.info(
                f"hydra.sweeper.seeds: {len(self.seeds)} jobs per trial; the pruner judges the first seed's job "
                f"(seed {self.seeds[0]}) alone, the later seeds run without the pruning callback "
                f"({', '.join(f'callbacks.{k}' for k in _pruning_callbacks(self.config)) or 'none configured'})"
            )

    def _failure_budget(self) -> int:
        return self.max_failures if self.max_failures is not None else self.n_trials

    def _run_trials(self, study: Any, space: Any) -> None:
        from bev360.study import WorkerLease, lease_dir

        with WorkerLease(lease_dir(self._storage_url())) as lease:
            self._trial_loop(study, space, lease)

    def _trial_loop(self, study: Any, space: Any, lease: Any) -> None:
        import optuna
        from optuna.trial import TrialState

        from bev360.study import FINISHED, reclaim_orphaned_trials, requeue_callback, tracked_running_trials

        requeue = requeue_callback(self.max_retry)
        start, failures, waiting = time.monotonic(), 0, False
        while True:
            for number in reclaim_orphaned_trials(study, requeue, self.grace_period):
                log.warning(
                    f"trial {number}: its worker died (lease free, or none left); queued again with the same "
                    "parameters"
                )
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
                optuna.storages.fail_stale_trials(study)  # heartbeats; the storage's callback re-queues
            timed_out = self.timeout is not None and time.monotonic() - start >= self.timeout
            busy = len(study.get_trials(deepcopy=False, states=(*FINISHED, TrialState.RUNNING)))
            if busy >= self.n_trials:
                # Nothing left to start: wait for the other workers' running trials, whose worker may yet die.
                others = tracked_running_trials(study)
                if not others or timed_out:
                    return
                if not waiting:
                    log.info(f"waiting for {len(others)} running trial(s) of other workers")
                    waiting = True
                time.sleep(min(5.0, self.heartbeat_interval / 2))
                continue
            if timed_out:
                log.info(
                    f"timeout of {self.timeout:.0f} s reached; rerun the same command to continue the study"
                )
                return
            if failures >= self._failure_budget():
                log.error(f"{failures} trials failed in this call (hydra.sweeper.max_failures); stopping")
                return
            outcome = self._run_one(study, space, lease)
            if outcome == "surplus":
                return
            failures += outcome == "fail"

    def _run_one(self, study: Any, space: Any, lease: Any) -> str:
        """Ask, launch and tell one trial; returns its outcome: complete, pruned, fail or surplus."""
        from optuna.trial import TrialState

        from bev360.study import FINISHED, LEASE_ATTR, worker_tag

        with warnings.catch_warnings():
            # We run the heartbeat thread ourselves, as Study.optimize would (below).
            warnings.filterwarnings("ignore", message="Heartbeat of storage is supposed to be used")
            trial = study.ask()
        # First thing: another worker that sees this RUNNING trial must find the lease of its live worker.
        study._storage.set_trial_system_attr(trial._trial_id, LEASE_ATTR, lease.attr())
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
        if self.seeds is None:
            job = self._run_job(study, trial, overrides, label=f"trial {trial.number}")
            if job.run_dir is not None:
                trial.set_user_attr("run_dir", str(job.run_dir))
            if job.outcome != "complete":
                return self._end(study, trial, job)
            assert job.value is not None
            for key, val in job.headline.items():
                trial.set_user_attr(key, val)
            if job.record_error is not None:
                trial.set_user_attr("record_error", job.record_error)
            study.tell(trial, job.value)
            return "complete"
        return self._run_seeds(study, trial, overrides)

    def _run_seeds(self, study: Any, trial: Any, overrides: list[str]) -> str:
        """Run one job per seed of ``hydra.sweeper.seeds`` for ``trial`` and tell Optuna their mean objective.

        Each seed's result goes into the trial's ``seed_results`` attribute (also when a later seed fails, which
        fails the trial); the headline attributes are the means over the seeds, with ``<name>_std`` beside them.
        """
        from bev360.study.trials import seed_statistics

        assert self.seeds is not None
        results: list[dict[str, Any]] = []
        for index, seed in enumerate(self.seeds):
            job = self._run_job(
                study,
                trial,
                [*overrides, *self._seed_overrides(seed, first=index == 0)],
                label=f"trial {trial.number} seed {seed}",
            )
            if job.run_dir is not None:
                # The trial's folder: its seeds' run folders are seed_<s> inside it.
                trial.set_user_attr("run_dir", str(job.run_dir.parent))
            if job.outcome == "complete":
                assert job.value is not None
                result: dict[str, Any] = {"seed": seed, "value": job.value, **job.headline}
                if job.run_dir is not None:
                    result["run_dir"] = str(job.run_dir)
                if job.record_error is not None:
                    result["record_error"] = job.record_error
                results.append(result)
                trial.set_user_attr("seed_results", results)  # kept as they come: a later failure keeps them
                continue
            if job.error is not None:
                job.error = f"seed {seed}: {job.error}"[:2000]
            return self._end(study, trial, job)
        stats = seed_statistics(results)
        for key, (mean, std) in stats.items():
            if key != "value":  # the objective's mean is the trial's value itself
                trial.set_user_attr(key, mean)
            trial.set_user_attr(f"{key}_std", std)
        stages = [r["stage"] for r in results if "stage" in r]
        if stages:
            trial.set_user_attr("stage", stages[0])
        study.tell(trial, stats["value"][0])
        return "complete"

    def _seed_overrides(self, seed: int, *, first: bool) -> list[str]:
        """What one seed's job adds to the trial's overrides: the seed, its own run folder, and (after the first
        seed) no pruning callback, so the pruner only ever sees the first seed's learning curve."""
        assert self.config is not None
        sweep = OmegaConf.to_container(
            self.config.hydra.sweep, resolve=False
        )  # the subdir's ${...} kept as is
        assert isinstance(sweep, dict)
        out = [f"seed={seed}", f"hydra.sweep.subdir={sweep['subdir']}/seed_{seed}"]
        if not first:
            out += [f"~callbacks.{key}" for key in _pruning_callbacks(self.config)]
        return out

    def _run_job(self, study: Any, trial: Any, overrides: list[str], label: str) -> JobResult:
        """Launch one job of ``trial`` and judge what it returned (the trial itself is not told here)."""
        import optuna

        # The thread study.optimize runs; ask-and-tell has no public handle on it (null without heartbeats).
        from optuna.storages._heartbeat import get_heartbeat_thread
        from optuna.trial import TrialState
        from submitit.core.utils import FailedJobError, UncompletedJobError

        from bev360.record import METRICS_FILE, SCORE_FIELDS, RecordError, read_record
        from bev360.study.pruning import active_trial
        from bev360.study.trials import JobResult

        try:
            # The storage and the trial go into the environment too, for a job that runs in another process.
            with (
                active_trial(trial, storage=self._storage_url()),
                get_heartbeat_thread(trial._trial_id, study._storage),
            ):
                ret = self.launcher.launch([overrides], initial_job_idx=trial.number)[0]
        except (FailedJobError, UncompletedJobError) as err:
            # A submitit job that ended without a result (killed, out of memory, its node lost, or an error
            # outside the task): this trial failed, as one that raised; max_failures decides whether to go on.
            log.error(f"{label}: its job ended without a result, recorded FAIL: {err}")
            return JobResult("fail", error=_job_error(err)[:2000])
        except BaseException as err:  # Ctrl-C (Lightning answers it with SystemExit) or a launcher fault
            trial.set_user_attr("error", f"interrupted ({type(err).__name__})")
            study.tell(trial, state=TrialState.FAIL)
            if isinstance(err, Exception):
                raise
            raise KeyboardInterrupt from err
        run_dir = Path(str(ret.hydra_cfg.hydra.runtime.output_dir)) if ret.hydra_cfg is not None else None
        error = ret._return_value if ret.status.name == "FAILED" else None  # JobReturn re-raises it on access
        if isinstance(error, optuna.TrialPruned):
            return JobResult("pruned", run_dir=run_dir)
        value = None if error is not None else ret.return_value
        if error is None and (value is None or not math.isfinite(float(value))):
            error = ValueError(
                f"the task returned {value!r}, not a finite objective: set optimized_metric to a logged metric"
            )
        if error is not None:
            return JobResult("fail", run_dir=run_dir, error=f"{type(error).__name__}: {error}"[:2000])
        assert value is not None  # checked with the error above
        job = JobResult("complete", run_dir=run_dir, value=float(value))
        if run_dir is not None:
            try:
                job.headline = read_record(run_dir / METRICS_FILE).headline((*SCORE_FIELDS, "stage"))
            except RecordError as err:  # the run finished and returned its objective: keep the trial, say why
                job.record_error = str(err)[:2000]
                log.warning(
                    f"{label} is complete ({float(value):.4g}), but its run record is unusable: {err}"
                )
        return job

    def _end(self, study: Any, trial: Any, job: JobResult) -> str:
        """Tell Optuna a trial that did not complete: PRUNED, or FAIL with the job's error."""
        from optuna.trial import TrialState

        if job.outcome == "pruned":
            study.tell(trial, state=TrialState.PRUNED)
            return "pruned"
        trial.set_user_attr("error", job.error)
        study.tell(trial, state=TrialState.FAIL)
        return "fail"

    # ------------------------------------------------------------------ K workers on one machine
    def _run_workers(self) -> None:
        assert self.config is not None
        study_dir = Path(str(self.config.hydra.sweep.dir))
        study_dir.mkdir(parents=True, exist_ok=True)
        self._prepare_data()
        procs = []
        url = self._storage_url()
        for index in range(self.workers):
            log_path = study_dir / f"worker_{index}.log"
            with open(log_path, "ab") as out:
                cmd = self._worker_command()
                procs.append(
                    (
                        index,
                        log_path,
                        subprocess.Popen(
                            cmd, stdout=out, stderr=subprocess.STDOUT, env=self._worker_env(index, url)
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
        # The storage URL (which may hold a password) goes through the environment: argv is public (`ps`).
        dropped = ("hydra.sweeper.workers=", "hydra.sweeper.worker=", "hydra.sweeper.storage=")
        hydra = [
            o
            for o in _override_list(self.config.hydra.overrides.hydra)
            if not o.lstrip("+~").startswith(dropped)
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

    def _worker_env(self, index: int, storage: str) -> dict[str, str]:
        from bev360.study.trials import STORAGE_ENV

        env = dict(os.environ)
        env[STORAGE_ENV] = storage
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


def _job_error(err: BaseException) -> str:
    """submitit's error about a job as one line: what became of the job and where its log is.

    submitit's text is a paragraph, a dashed rule and the job's output (``UncompletedJobError``) or traceback
    (``FailedJobError``); the line keeps the paragraph and, of a traceback, its last line (the exception).
    """
    blocks = re.split(r"\n-{4,}\n", str(err))
    line = " ".join(blocks[0].split())
    if type(err).__name__ == "FailedJobError" and len(blocks) > 1 and blocks[1].strip():
        line += " " + blocks[1].strip().splitlines()[-1].strip()
    return f"{type(err).__name__}: {line}"


def _checked_seeds(seeds: Sequence[int] | None) -> list[int] | None:
    """``hydra.sweeper.seeds`` as a list of distinct integers (None: one job per trial, at the config's seed)."""
    if seeds is None:
        return None
    out = list(seeds)
    if not out:
        raise ValueError(
            "hydra.sweeper.seeds is empty: list the seeds each trial runs (e.g. [0, 1, 2]), or set it to null "
            "for one job per trial at the config's `seed`"
        )
    bad = [s for s in out if isinstance(s, bool) or not isinstance(s, int)]
    if bad:
        raise ValueError(f"hydra.sweeper.seeds must list integers, got {bad}")
    repeated = sorted({s for s in out if out.count(s) > 1})
    if repeated:
        raise ValueError(
            f"hydra.sweeper.seeds lists {repeated} more than once; each seed runs once per trial, list it once"
        )
    return out


def _pruning_callbacks(config: DictConfig) -> list[str]:
    """The keys under ``callbacks`` whose node builds the pruning callback (``TrialPruning``)."""
    from bev360.study.trials import TRIAL_PRUNING_TARGET

    callbacks = config.get("callbacks") or {}
    return [
        str(key)
        for key, node in callbacks.items()
        if isinstance(node, DictConfig) and node.get("_target_") == TRIAL_PRUNING_TARGET
    ]


def _cuda_device_count() -> int:
    import torch

    return torch.cuda.device_count() if torch.cuda.is_available() else 0


def _override_list(node: Any) -> list[str]:
    """A ``hydra.overrides.*`` list node as a plain list of override strings."""
    items = OmegaConf.to_container(node)
    assert isinstance(items, list)
    return items
