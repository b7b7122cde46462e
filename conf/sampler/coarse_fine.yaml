# @package model.sampler
# Coarse/fine sparse sampler (PointBeV style); training samples pillars, evaluation is dense.
_target_: bev360.models.samplers.CoarseFineSampler
_partial_: true
compat: ${compat.name}
n_coarse: 2500
n_anchor: 100
n_fine: 2500
fine_window: 9
