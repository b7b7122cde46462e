# @package model.sampler
# Dense grid sampler (Simple-BEV style, the reference's dense model); completed by BEVNet with
# in_channels, grid and camera.
_target_: bev360.models.samplers.DenseSampler
_partial_: true
compat: ${compat.name}
