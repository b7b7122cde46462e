# @package model.sampler
# Coarse/fine sparse sampler (PointBeV style); training samples pillars, evaluation is dense.
_target_: bev360.models.samplers.CoarseFineSampler
_partial_: true
# Compat switches (docs/reference.md#reference-quirks): one coarse permutation per batch
# (#quirk-shared-coarse-permutation), fine truncation order score | raster (#quirk-fine-truncation-in-raster-order),
# embedded coordinates normalized | raw_metres (#quirk-raw-metre-embedding).
shared_coarse_permutation: ${compat.shared_coarse_permutation}
fine_order: ${compat.fine_order}
embedding_coords: ${compat.embedding_coords}
n_coarse: 2500
n_anchor: 100
n_fine: 2500
fine_window: 9
