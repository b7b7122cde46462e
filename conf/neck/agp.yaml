# @package model.neck
# AGP neck of the coarse/fine reference.
_target_: bev360.models.necks.AGPNeck
_partial_: true
out_channels: 128
