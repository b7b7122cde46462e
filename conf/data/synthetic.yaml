# The synthetic set in the real Dur360BEV layout; generated into `root` on first use (prepare_data).
_target_: bev360.data.Dur360BEVDataModule
_convert_: all
root: ${paths.data_dir}/synthetic
version: initial
# per device: under DDP every process loads batch_size frames
batch_size: 4
num_workers: 0
pin_memory: false
persistent_workers: false
target_mode: legacy
# the targets are rasterised on the one grid the model predicts on
grid: ${grid}
# (H, W) the frames are resized to, each divisible by 16; null keeps 640×1280
image_size: null
classes: [vehicle]
shuffle_train: true
# keep loaded items in memory for later epochs (about 1 MB per frame at 256 × 512; with persistent_workers)
cache: false
drop_last: false
# kwargs of bev360.data.synthetic.generate: the default set (synthetic.DEFAULT_FRAMES frames, seed 0)
synthetic:
  frames: 480
  seed: 0
  workers: 2
