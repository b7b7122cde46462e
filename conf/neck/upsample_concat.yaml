# @package model.neck
# Upsample the stride-16 map, concatenate with stride 8, 3×3 convs to 128 channels (the dense reference).
_target_: bev360.models.necks.UpsampleConcatNeck
_partial_: true
mid_channels: 512
out_channels: 128
