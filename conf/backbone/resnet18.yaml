# @package model.backbone
_target_: bev360.models.backbones.Backbone
name: resnet18
# null: random init; a local state-dict path; or "hub" for the timm download (opt-in)
pretrained: null
# Compat switches (docs/reference.md#reference-quirks). Input normalisation: imagenet, reference (the reference's
# choice for the family), dur360bev, center or none (#quirk-no-imagenet-normalisation).
normalize: ${compat.normalize}
# The reference library's EfficientNet BatchNorm momentum/eps; ignored for ResNets
# (#quirk-efficientnet-batchnorm-settings).
reference_batchnorm: ${compat.reference_batchnorm}
