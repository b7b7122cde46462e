# Main training config: `python -m bev360.train [group=option ...] [key=value ...]`.
# Groups after `_self_` override the keys below; `experiment=`, `hparams_search=` and `debug=` come last so they win.
defaults:
  - _self_
  - data: synthetic
  - model: bev
  - backbone: resnet18
  - sampler: dense
  - neck: null
  - loss: focal
  - trainer: cpu
  - logger: csv
  - callbacks: default
  - paths: default
  - hydra: default
  - compat: clean
  - experiment: null
  # an Optuna study (`hparams_search=gamma_optuna`): the sweeper, its search space and the pruning callback
  - hparams_search: null
  - debug: null

task_name: train
tags: [dev]
# Global seed for lightning.seed_everything(workers=True); 0 is a valid seed, null draws a random one.
seed: 0
train: true
# Test the best checkpoint after fitting.
test: true
# Resume: a checkpoint path, or `last` for last.ckpt of the newest earlier run of this task_name.
ckpt_path: null
# The value train() returns to a sweeper (a key logged by BEVLitModule).
optimized_metric: val/iou_100
# true: trainer.deterministic → torch.use_deterministic_algorithms(True), made warn-only when the model is set
# up. Ops with a deterministic kernel use it (on CPU every op of the models has one, so CPU resumes are exact);
# on CUDA grid_sample / bilinear interpolate backward have none and warn instead of raising (see the README,
# "Determinism, GPUs and several processes").
deterministic: false
# torch.set_float32_matmul_precision before fitting: null (leave torch's default, "highest"), highest, high or
# medium. high / medium let fp32 matmuls on CUDA use TF32 (cuDNN convolutions do by default); medium also lets
# oneDNN matmuls on CPU use bf16. For 32-true runs on GPU; bf16-mixed already runs matmuls in bf16.
float32_matmul_precision: null

# One geometry for everything: the model's lattice, the range crops of the metric and the target check.
grid:
  _target_: bev360.geometry.BEVGrid
  rows: 200
  cols: 200
  resolution: 0.5
  # metres below the camera (down-positive), docs/reference.md#lifting-lattice
  heights: [-3.375, -2.125, -0.875, 0.375, 1.625, 2.875, 4.125, 5.375]

camera:
  _target_: bev360.geometry.DualFisheyeCamera
  # equidistant lenses of the Ricoh Theta S as the reference models them (docs/reference.md#camera-model)
  fov_deg: 203.0
  image_size: [640, 1280]
