# @package _global_
# Optuna study of the focal-loss γ on the quickstart, run by the project's Optuna sweeper:
#   python -m bev360.train hparams_search=gamma_optuna [hydra.sweeper.n_trials=N] [hydra.sweeper.storage=URL] \
#       [hydra.sweeper.study_name=S] [hydra.sweeper.workers=K] [any train override]
# Rerunning the same command resumes the study until it holds n_trials finished (complete or pruned) trials.
# Each trial is a job of conf/train.yaml with the command line's overrides and its parameters, in
# <paths.log_dir>/optuna/<study_name>/trial_<n>/; optuna-dashboard opens the storage.
defaults:
  - override /experiment: quickstart
  - override /hydra/sweeper: bev360_optuna

# the objective: what each job returns to the sweeper, and what the pruner watches after every validation
optimized_metric: val/iou_100

callbacks:
  optuna_pruning:
    _target_: bev360.study.pruning.TrialPruning
    monitor: ${optimized_metric}

hydra:
  mode: MULTIRUN
  sweep:
    dir: ${paths.log_dir}/optuna/${hydra.sweeper.study_name}
    subdir: trial_${hydra.job.num}
  sweeper:
    study_name: gamma_optuna
    # null: sqlite:///<paths.log_dir>/optuna/<study_name>.db; journal:<file> for workers > 1 on one machine;
    # postgresql+psycopg2://user@host/db for several machines (each runs the same command).
    # A password never goes into this file or onto the command line as text: write it as an interpolation,
    #   'hydra.sweeper.storage=postgresql+psycopg2://user:${oc.env:BEV360_STORAGE_PASSWORD}@host/db'
    # (single quotes, so the shell leaves ${...} alone), with BEV360_STORAGE_PASSWORD exported. The run's
    # .hydra/*.yaml keep the interpolation, not the password; tables, logs and the dashboard hint show it as ***,
    # and the workers receive the URL through their environment, not their command line.
    storage: null
    direction: maximize
    # total finished trials (the paper's grid has 8 points; TPE needs a few more to beat it)
    n_trials: 20
    # worker processes on this machine sharing the storage
    workers: 1
    # start no new trial after this many seconds (null: no limit)
    timeout: null
    # failed trials in one call before the sweep stops with an error (null: n_trials)
    max_failures: null
    # seeds per trial: null runs one job per trial at the config's `seed`; a list, e.g. [0, 1, 2], runs each
    # trial's point once per seed (seed=<s>, in trial_<n>/seed_<s>/), tells Optuna the mean objective over the
    # seeds and keeps each seed's result as the trial's `seed_results` (seed, value, IoUs, run dir), with the
    # means and `<name>_std` (e.g. iou_100_std) beside them. A seed that fails fails the trial, with its error.
    # Pruning: only the first seed's job reports to the pruner (the later ones run without
    # callbacks.optuna_pruning), so every trial is judged on the same seed's learning curve; a pruned first
    # seed ends the trial. `seed=` on the command line or in params cannot be combined with seeds.
    seeds: null
    # a worker that dies mid-trial: on a journal or SQLite file its lease lock (beside the file) is freed at once;
    # on a database its heartbeats (every heartbeat_interval s) stop and the trial is failed after grace_period s.
    # Either way a copy of the trial is queued again, at most max_retry times, and the next worker runs it.
    heartbeat_interval: 30
    grace_period: 120
    max_retry: 3
    # seconds to wait for a SQLite file locked by another process; then the sweep stops with exit status 2
    storage_timeout: 60
    # with a seed, trial n samples with seed + n; constant_liar spreads parallel workers' TPE suggestions
    sampler:
      _target_: optuna.samplers.TPESampler
      seed: 0
      n_startup_trials: 5
      constant_liar: true
    # steps are epochs (one report per validation); no pruning before epoch 1 or before 3 trials finished
    pruner:
      _target_: optuna.pruners.MedianPruner
      n_startup_trials: 3
      n_warmup_steps: 1
    params:
      model.loss.gamma: interval(0.0, 5.0)
    # trials that run first, in this order, before the sampler draws: a spread over γ's range, so even a
    # short study shows the whole curve; each once per study
    enqueue:
      - {model.loss.gamma: 0.0}
      - {model.loss.gamma: 5.0}
      - {model.loss.gamma: 2.0}
      - {model.loss.gamma: 1.0}
