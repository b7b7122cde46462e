# Optuna study of the focal-loss γ (platform_notes.md §2.2–§2.3), run by
#   python -m bev360.sweep --spec sweeps/gamma_optuna.yaml [--n-trials N] [--storage URL] [--workers K] -- <overrides>
# Every trial composes conf/train.yaml with `overrides` below, then the command line's, then its parameters,
# and calls bev360.train.train(cfg) with its output dir at logs/optuna/<study_name>/trial_<n>/.
# Rerunning the same command resumes the study until it holds n_trials finished (complete or pruned) trials.

study_name: gamma_optuna
direction: maximize
# a key of the metrics train(cfg) returns; also what the pruner watches after every validation epoch
metric: val/iou_100
# total finished trials (the paper's grid has 8 points; TPE needs a few more to beat it)
n_trials: 20
# stop after this many failed trials in one call (null: n_trials)
max_failures: null
# null: sqlite:///<paths.log_dir>/optuna/<study_name>.db
storage: null

overrides:
  - experiment=quickstart

# Trials run first, in this order, before the sampler draws: a spread over γ's range, so even a short study
# shows the whole curve. Each is enqueued once per study (resumes and other workers skip existing ones).
enqueue:
  - {model.loss.gamma: 0.0}
  - {model.loss.gamma: 5.0}
  - {model.loss.gamma: 2.0}
  - {model.loss.gamma: 1.0}

# name = a Hydra override key; type float | int | categorical; float/int take low, high, optional log or step
params:
  model.loss.gamma:
    type: float
    low: 0.0
    high: 5.0

# any optuna.samplers class (or tpe, random, gp, qmc, cmaes) and its keyword arguments;
# with a seed, trial n samples with seed + n. constant_liar spreads parallel workers' TPE suggestions.
sampler:
  name: TPESampler
  seed: 0
  n_startup_trials: 5
  constant_liar: true

# any optuna.pruners class (or median, percentile, hyperband, ...) and its arguments, or null for none.
# Steps are epochs (one report per validation); no pruning before epoch 1 or before 3 trials finished.
pruner:
  name: MedianPruner
  n_startup_trials: 3
  n_warmup_steps: 1
