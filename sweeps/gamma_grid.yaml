# The paper's focal-loss γ grid as one Hydra multirun (docs/reference.md#grid-multirun): 8 jobs, one run dir
# and one metrics.json each, under logs/gamma_grid/multiruns/<date>_<time>/<job>/.
#   python -m bev360.train --config-dir sweeps --config-name gamma_grid sampler=coarse_fine backbone=efficientnet_b0
# Extra comma lists on the command line multiply the grid (e.g. `seed=0,1` → 16 jobs); `make sweep-grid`.
# Each run records its seed in metrics.json, and `python -m bev360.report` aggregates the runs that differ only in
# seed: mean ± std, the 95 % Student-t interval of the mean and n per γ, error bars in the plots.
defaults:
  - train
  - _self_

task_name: gamma_grid
tags: [gamma_grid]

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      model.loss.gamma: 0,0.2,0.4,0.6,0.8,1,2,5
