# The LiDAR BEV teacher (docs/distillation.md): bev360.models.lidar.LidarBEVNet trained by LidarTeacherModule with
# everything else of model/bev.yaml (loss, optimizer, scheduler, compat switches, lattice). It reads the batch's
# LiDAR points, not the image, so it takes no backbone, neck or sampler (experiment=lidar_teacher drops them).
defaults:
  - bev
  - _self_

_target_: bev360.distill.LidarTeacherModule
lidar_net:
  _target_: bev360.models.lidar.LidarBEVNet
  _partial_: true
  # features per cell out of the pillar encoder (per-point MLP, max over the cell's points)
  pillar_channels: 64
  # width of the BEV U-Net and of the features a student distils (model.distill.teacher_channels)
  bev_channels: 64
  head_channels: null
  # stored LiDAR columns read per point (bev360.data.layout.LIDAR_FIELDS)
  point_fields: [x, y, z, intensity]
  # metres, z up in the LiDAR frame; points outside the band are dropped
  z_range: [-5.0, 5.0]
