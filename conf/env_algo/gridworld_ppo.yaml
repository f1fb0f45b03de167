# @package _global_
# PPO on the grid world (one-hot cell observation, categorical policy).
algo:
  total_frames: 50000
  num_envs: 64
  steps_per_batch: 32
  gamma: 0.99
  lr: 1.0e-3
  lr_end: 1.0e-3
  minibatch_size: 512
  eval_interval: 10240
  # Tuned on the observation and rewards in the plant's own units (the defaults calibrate both).
  obs_norm: false
  reward_scale: 1.0
