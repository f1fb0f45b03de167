# @package _global_
# PPO on the tank over a range of conditions (draft).
algo:
  total_frames: 1024000
  num_envs: 256
  steps_per_batch: 100
  gamma: 0.99
  lr: 1.0e-3
  lr_end: 1.0e-5
  epochs: 10
  minibatch_size: 2048
  obs_scale: [0.2, 0.4, 0.2, 2.0, 2.0, 2.0, 2.0, 0.5, 0.5, 0.5, 0.5]
  eval_interval: 204800
