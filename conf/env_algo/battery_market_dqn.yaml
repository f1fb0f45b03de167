# @package _global_
# DQN on the battery with real day-ahead prices: chosen on the validation split (2023), never on
# the test split (why each value and what else was tried: docs/tuning.md, battery_market).
env:
  reward: scaled
algo:
  total_frames: 500000
  num_envs: 256
  steps_per_batch: 4
  gamma: 0.99
  hidden: [128, 128]
  lr: 1.0e-3
  lr_end: 1.0e-4
  batch_size: 512
  buffer_size: 500000
  updates_per_batch: 8
  learning_starts: 5000
  epsilon: 1.0
  epsilon_end: 0.02
  epsilon_decay_frames: 200000
  eval_interval: 50000
