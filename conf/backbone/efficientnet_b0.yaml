# @package model.backbone
_target_: bev360.models.backbones.Backbone
name: efficientnet_b0
# null: random init; a local state-dict path; or "hub" for the timm download (opt-in)
pretrained: null
# auto: ImageNet statistics under compat clean, the reference's choice under compat paper
normalize: auto
compat: ${compat.name}
