# @package _global_
# Sensible behaviour: gradients zeroed per optimizer step, losses masked to the predicted cells,
# normalised coordinate embedding, ImageNet normalisation, RangeIoU counts every batch once.
compat:
  name: clean
