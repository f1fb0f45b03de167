# @package _global_
# PPO on the battery: the tuned defaults of this pair. Whole days per batch (24 steps x 256
# plants), gamma = 1 (the day is the whole problem), a small entropy bonus.
algo:
  total_frames: 600000
  num_envs: 256
  steps_per_batch: 24
  gamma: 1.0
  gae_lambda: 0.95
  lr: 1.0e-3
  lr_end: 1.0e-5
  epochs: 10
  minibatch_size: 2048
  entropy_coeff: 0.01
  eval_interval: 122880
