# @package _global_
# Tabular Q-learning on the battery (why each value: docs/experiments/2026-12-tuning.md).
env:
  n_charge_bins: 21
algo:
  total_frames: 3000000
  num_envs: 1024
  steps_per_batch: 24
  gamma: 1.0
  alpha: 0.5
  alpha_end: 0.01
  alpha_decay_frames: 3000000
  epsilon: 1.0
  epsilon_end: 0.05
  epsilon_decay_frames: 2000000
  initial_value: -5.0
  eval_interval: 500000
