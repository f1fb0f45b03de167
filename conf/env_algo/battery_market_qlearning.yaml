# @package _global_
# Tabular Q-learning on the battery with real day-ahead prices: chosen on the validation split
# (2023), never on the test split (why each value: docs/experiments/2026-12-tuning.md, battery_market).
env:
  reward: scaled
  n_price_bins: 8
algo:
  total_frames: 6000000
  num_envs: 1024
  steps_per_batch: 24
  gamma: 0.99
  alpha: 0.5
  alpha_end: 0.01
  alpha_decay_frames: 6000000
  epsilon: 1.0
  epsilon_end: 0.05
  epsilon_decay_frames: 4000000
  initial_value: 0.0
  eval_interval: 1000000
