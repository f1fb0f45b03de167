# @package _global_
# DQN on the grid world (one-hot cell observation).
algo:
  total_frames: 50000
  num_envs: 64
  steps_per_batch: 1
  gamma: 0.99
  batch_size: 256
  buffer_size: 100000
  tau: 0.01
  learning_starts: 1000
  epsilon: 1.0
  epsilon_end: 0.05
  epsilon_decay_frames: 10000
  eval_interval: 5000
  lr: 1.0e-3
  lr_end: 1.0e-4
  # Tuned on the observation and rewards in the plant's own units (the defaults calibrate both).
  obs_norm: false
  reward_scale: 1.0
  hidden: [64, 64]
  updates_per_batch: 1
