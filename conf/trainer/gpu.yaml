defaults:
  - default

accelerator: gpu
devices: 1
# bf16-mixed autocast; for 32-true, the top-level float32_matmul_precision=high allows TF32 matmuls.
# deterministic=true is warn-only here: grid_sample / interpolate backward have no deterministic CUDA kernel.
precision: bf16-mixed
