# qlearning: every hyperparameter and its default is a field of the dataclass in rl4eng/agents/qlearning.py
# (`python -m rl4eng.train algo=qlearning --cfg job` prints them all). Per-plant settings live in
# conf/env_algo/<env>_qlearning.yaml.
defaults:
  - qlearning_schema
  - _self_
