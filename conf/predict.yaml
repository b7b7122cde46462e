# Prediction on one's own frames: `python -m bev360.predict ckpt_path=PATH input=PATH out=DIR`.
# The model (architecture, grid, camera, input size) comes from the checkpoint or pretrained folder, read as data.
# Every output goes to `out`: <stem>.npz and <stem>.png per frame, bev.mp4 for a video, summary.json, predict.log.
defaults:
  - _self_

task_name: predict

# a bev360 training checkpoint (.ckpt) or a pretrained folder (config.json + model.safetensors)
ckpt_path: ???
# an image, a folder of images (sorted by name) or a video file (whatever OpenCV reads: mp4, avi, mov, ...)
input: ???
# the output folder (created; a rerun into it predicts only frames without an npz, unless overwrite=true)
out: ???
# dual_fisheye: frames as the camera records them, two square lens images side by side (e.g. 1280 x 640);
# equirect: 2:1 equirectangular panoramas (e.g. 2048 x 1024), remapped through the model's camera
input_format: dual_fisheye
batch_size: 4
# loader worker processes (a video is decoded in order by at most one)
num_workers: 0
# auto | cpu | cuda | mps (a Lightning accelerator; one device)
device: auto
# a Lightning precision: 32-true, bf16-mixed, 16-mixed, bf16-true, ...
precision: 32-true
# cells with P(vehicle) above it are vehicle in the pictures (the npz holds the probability itself)
threshold: 0.5
# write <stem>.png per frame
png: true
# redo frames whose <stem>.npz exists in out
overwrite: false
# every stride-th frame (of a video, or image of a folder)
stride: 1
# at most this many frames (after stride); null: all
limit: null
# Lightning's progress bar
progress: true
# most pixels an input frame may hold (64 Mpx: an 8192 x 4096 panorama twice over); an image whose header declares
# more is refused before it is decoded
max_pixels: 67108864
video:
  # frame rate of bev.mp4; null: the input's (divided by stride)
  fps: null

hydra:
  run:
    dir: ${out}
  sweep:
    dir: ${out}
    subdir: ${hydra.job.num}
  # no .hydra folder: out holds the predictions, summary.json and the log only
  output_subdir: null
  job:
    chdir: false
  help:
    app_name: bev360.predict
    header: |
      ${hydra.help.app_name}: run a trained bev360 model on images, a folder of images or a video.

      python -m bev360.predict ckpt_path=PATH input=PATH out=DIR [input_format=dual_fisheye|equirect]
          [batch_size=4] [device=auto|cpu|cuda|mps] [precision=32-true] [threshold=0.5] [png=true]
          [stride=1] [limit=null] [overwrite=false] [video.fps=null] [num_workers=0] [max_pixels=67108864]
    footer: |
      Outputs in out: <stem>.npz (seg: P(vehicle) float32 (R, C), center, offset, mask, grid rows/cols/resolution/
      extent), <stem>.png (input, P(vehicle), thresholded map), bev.mp4 for a video, summary.json.
      Use --hydra-help to view Hydra specific help.
    template: |
      ${hydra.help.header}
      == Options (key=value) ==

      $CONFIG
      ${hydra.help.footer}
