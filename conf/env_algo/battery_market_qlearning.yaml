# @package _global_
# Tabular Q-learning on the battery with real day-ahead prices: the state is the hour, the last
# day, the rank of the price now among 24 prices (8 bins) and the charge (11 bins), 4224 states
# (see rl4eng/plants/battery_market/env.py). Chosen on the validation split (2023, 100 periodic
# episodes; seed 0): 0.27. Tried: 4 price bins and 3M frames 0.25; 21 charge and 6 price bins
# 0.27 (6M frames).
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
