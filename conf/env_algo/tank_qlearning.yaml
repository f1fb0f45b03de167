# @package _global_
# Tabular Q-learning on the tank, the chapter's five flow rates (why: docs/experiments/2026-12-tuning.md).
env:
  action_mode: discrete
  n_level_bins: 100
algo:
  total_frames: 1000000
  num_envs: 1024
  steps_per_batch: 100
  gamma: 0.95
  alpha: 0.5
  alpha_end: 0.01
  alpha_decay_frames: 1000000
  epsilon: 1.0
  epsilon_end: 0.02
  epsilon_decay_frames: 650000
  initial_value: -100.0
  eval_interval: 204800
