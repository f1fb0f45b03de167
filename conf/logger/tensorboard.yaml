# TorchRL's tensorboard logger (pip install -e '.[tensorboard]'; tensorboard --logdir outputs).
defaults:
  - logger_schema
  - _self_
backend: tensorboard
