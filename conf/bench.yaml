# Cost of a model configuration: `python -m bev360.bench experiment=paper_dense_rn101 [bench.*=...] [overrides]`.
# Composes conf/train.yaml (every train override works here) and adds the `bench` options below.
defaults:
  - train
  - _self_

bench:
  # write the figures as JSON here too (null: print only)
  out: null
  # false: parameters and GMACs only
  timing: true
  batch: 2
  # null: cuda when available, else cpu
  device: null
  precisions: [fp32, bf16]
  # torch: the precisions above on `device`; onnxruntime: an fp32 ONNX export of the deployed network, timed in
  # onnxruntime on the CPU (CPUExecutionProvider), inference only
  runtimes: [torch, onnxruntime]
  repeats: 5
  warmup: 1
  # [H, W] of the timed input, each divisible by 16; null: data.image_size, else the camera's
  image_size: null
  # false: time random-init weights (cost does not depend on them; nothing is downloaded or read)
  keep_pretrained: false
