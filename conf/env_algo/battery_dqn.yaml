# @package _global_
# DQN on the battery: the tuned defaults of this pair (why each value: docs/experiments/2026-12-tuning.md).
algo:
  total_frames: 400000
  num_envs: 256
  steps_per_batch: 4
  gamma: 1.0
  hidden: [128, 128]
  lr: 1.0e-3
  lr_end: 1.0e-4
  batch_size: 512
  buffer_size: 100000
  tau: 0.01
  updates_per_batch: 8
  learning_starts: 5000
  epsilon: 1.0
  epsilon_end: 0.02
  epsilon_decay_frames: 160000
  eval_interval: 50000
  # Tuned on the observation and rewards in the plant's own units (the defaults calibrate both).
  obs_norm: false
  reward_scale: 1.0
