# The real Dur360BEV dataset (download: `python -m bev360.data download`); root from $DUR360BEV_ROOT.
_target_: bev360.data.Dur360BEVDataModule
_convert_: all
root: ${oc.env:DUR360BEV_ROOT,data/Dur360BEV_Dataset}
version: initial
# per device: under DDP every process loads batch_size frames
batch_size: 6
num_workers: 4
pin_memory: true
persistent_workers: true
target_mode: legacy
# the targets are rasterised on the one grid the model predicts on
grid: ${grid}
image_size: null
classes: [vehicle]
shuffle_train: true
# keep loaded items in memory for later epochs (about 1 MB per frame at 256 × 512; with persistent_workers)
cache: false
drop_last: false
synthetic: null
