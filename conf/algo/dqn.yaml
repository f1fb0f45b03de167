# dqn: every hyperparameter and its default is a field of the dataclass in rl4eng/agents/dqn.py
# (`python -m rl4eng.train algo=dqn --cfg job` prints them all). Per-plant settings live in
# conf/env_algo/<env>_dqn.yaml.
defaults:
  - dqn_schema
  - _self_
