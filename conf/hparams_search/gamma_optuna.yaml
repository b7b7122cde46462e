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
    # postgresql+psycopg2://user@host/db for several machines (each runs the same command)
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
