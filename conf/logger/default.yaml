# CSV (always offline, read by notebooks) + W&B (offline by default).
defaults:
  - csv
  - wandb
