# Export a trained model: `python -m bev360.export ckpt_path=PATH format=onnx|torch_export|hf out=PATH`.
# The model (architecture, grid, camera, input size) comes from the checkpoint or pretrained folder, read as data.
# Written: `out` (the .onnx file, the .pt2 program or the pretrained folder) and `<out name>.export.json` beside it;
# Hydra itself writes nothing (no .hydra folder, no log file).
defaults:
  - _self_
  - override hydra/job_logging: stdout

task_name: export

# a bev360 training checkpoint (.ckpt) or a pretrained folder (config.json + model.safetensors)
ckpt_path: ???
# onnx: an ONNX file run in onnxruntime; torch_export: a torch.export program (.pt2);
# hf: a pretrained folder (model.safetensors, config.json, README.md model card)
format: ???
# the file (onnx, torch_export) or folder (hf) to write
out: ???

export:
  # largest |Δ| allowed between the reloaded export and PyTorch fp32, on every output, at batch 1 and 2
  tolerance: 1.0e-3
  # a folder of raw dual-fisheye images for the parity check, used when the checkpoint's data root is absent;
  # null: frames of the synthetic renderer then
  frames: null
  # ONNX opset (4-D GridSample needs >= 16)
  opset: 18

hub:
  # format=hf only: also push the folder to this Hugging Face Hub repository (user/name; created if missing).
  # The token comes from the environment (HF_TOKEN) or `hf auth login`, never from here.
  repo_id: null
  # a new repository is private (null: the Hub's default)
  private: null

hydra:
  run:
    # nothing is written here: no .hydra folder (output_subdir null), the log goes to stdout
    dir: .
  output_subdir: null
  job:
    chdir: false
  help:
    app_name: bev360.export
    header: |
      ${hydra.help.app_name}: export a trained bev360 model to ONNX, a torch.export program or a portable folder.

      python -m bev360.export ckpt_path=PATH format=onnx|torch_export|hf out=PATH
          [export.tolerance=1e-3] [export.frames=DIR] [export.opset=18] [hub.repo_id=user/name]
    footer: |
      The exported graph takes `image` (B, 3, H, W) float32 in [0, 1] (the upright frame at the model's input size,
      dynamic batch) and returns `seg` logits, `center` and `offset`. After exporting, the file is loaded back
      (onnxruntime on the CPU, torch.export.load, BEVNet.from_pretrained) and compared with PyTorch at batch 1
      and 2; a max |Δ| above export.tolerance fails the command and removes the file.
      Use --hydra-help to view Hydra specific help.
    template: |
      ${hydra.help.header}
      == Options (key=value) ==

      $CONFIG
      ${hydra.help.footer}
