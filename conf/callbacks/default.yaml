defaults:
  - model_checkpoint
  - lr_monitor
  - rich_progress_bar
  - bev_picture
  - _self_
