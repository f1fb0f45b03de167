# TorchRL's wandb logger (pip install -e '.[wandb]'; offline unless logger.wandb_mode=online).
defaults:
  - logger_schema
  - _self_
backend: wandb
