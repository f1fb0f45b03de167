# ppo: every hyperparameter and its default is a field of the dataclass in rl4eng/agents/ppo.py
# (`python -m rl4eng.train algo=ppo --cfg job` prints them all). Per-plant settings live in
# conf/env_algo/<env>_ppo.yaml.
defaults:
  - ppo_schema
  - _self_
