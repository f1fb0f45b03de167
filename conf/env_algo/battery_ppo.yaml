# @package _global_
# PPO on the battery: whole days per batch (24 steps x 512 plants); why each value: docs/experiments/2026-12-tuning.md.
algo:
  total_frames: 600000
  num_envs: 512
  steps_per_batch: 24
  gamma: 1.0
  gae_lambda: 0.95
  lr: 2.0e-3
  lr_end: 1.0e-5
  epochs: 10
  minibatch_size: 4096
  entropy_coeff: 0.01
  eval_interval: 122880
  # Tuned on the observation and rewards in the plant's own units (the defaults calibrate both).
  obs_norm: false
  reward_scale: 1.0
