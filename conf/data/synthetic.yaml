# The synthetic set in the real Dur360BEV layout; generated into `root` on first use (prepare_data).
_target_: bev360.data.Dur360BEVDataModule
_convert_: all
root: ${paths.data_dir}/synthetic
version: initial
# per device: under DDP every process loads batch_size frames
batch_size: 4
num_workers: 0
# seconds a loader waits for a worker's next batch before it stops with an error naming this key
# (0: no limit); only with num_workers > 0
timeout: 120
pin_memory: false
persistent_workers: false
target_mode: legacy
# the targets are rasterised on the one grid the model predicts on
grid: ${grid}
# (H, W) the frames are resized to, each divisible by 16; null keeps 640×1280
image_size: null
classes: [vehicle]
# label name → class group (vehicle, pedestrian) or null (ignored on purpose); exact match, case included. Names
# not listed are ignored and reported in one warning per split, and by `python -m bev360.data verify`. Add one
# with e.g. +data.class_map.car=vehicle. Default: the reference's classes, Car/Bus/Truck = the benchmark's "Car"
# (bev360.data.targets.DEFAULT_CLASS_MAP; Cyclist/Pole/Tree are the synthetic set's distractors)
class_map:
  Car: vehicle
  Bus: vehicle
  Truck: vehicle
  Pedestrian: pedestrian
  Cyclist: null
  Pole: null
  Tree: null
# plausibility limits of every label line, metres (bev360.data.layout.LabelLimits): each size h w l in
# (0, max_size_m], centre |x|, |y| <= max_xy_m and |z| <= max_z_m, all finite; a line past them is an error
# naming its file and line
label_limits:
  max_size_m: 30.0
  max_xy_m: 200.0
  max_z_m: 20.0
# where validation comes from (docs/validation.md): train_holdout (compat=clean) carves val_fraction of the
# training frames in val_blocks evenly spaced contiguous blocks, dropping val_guard frames either side of each from
# training; test_block (compat=paper) validates on the held-out test block, as the reference. test is always that block
val_source: ${compat.val_source}
val_fraction: 0.1
val_blocks: 4
# synthetic frames are drawn independently, so nothing leaks; 2 keep the protocol of the real set
val_guard: 2
shuffle_train: true
# keep loaded items in memory for later epochs (about 1 MB per frame at 256 × 512; with persistent_workers)
cache: false
drop_last: false
# read each frame's LiDAR sweep (items get `points`): true, false, or train (the training split only, for
# distillation); only models that use them need it (docs/distillation.md)
load_lidar: false
# the one folder the synthetic set is generated into on first use: the default root. Any other data.root must
# already hold a data set (make one with `python -m bev360.data synth --out DIR`), so a mistyped root is an error,
# not half a gigabyte of frames written into it
generate_into: ${paths.data_dir}/synthetic
# kwargs of bev360.data.synthetic.generate: the default set (synthetic.DEFAULT_FRAMES frames, seed 0)
synthetic:
  frames: 480
  seed: 0
  workers: 2
  # render OS1-128 sweeps too (about 9.4 MB per frame); true on a set generated without them renders only those
  lidar: false
