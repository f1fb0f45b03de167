# @package _global_
# PPO on the battery with real day-ahead prices: chosen on the validation split (2023), never on
# the test split (why each value and what else was tried: docs/experiments/2026-12-tuning.md, battery_market).
env:
  reward: scaled
algo:
  total_frames: 430080
  num_envs: 512
  steps_per_batch: 24
  gamma: 0.995
  gae_lambda: 0.9
  lr: 1.0e-3
  lr_end: 1.0e-5
  epochs: 10
  minibatch_size: 4096
  entropy_coeff: 0.01
  hidden: [128, 128]
  eval_interval: 61440
  # Tuned on the observation and rewards in the plant's own units (the defaults calibrate both).
  obs_norm: false
  reward_scale: 1.0
