# TorchRL's csv logger (the default: plain files, nothing to start).
defaults:
  - logger_schema
  - _self_
backend: csv
