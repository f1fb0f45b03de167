# @package _global_
# PPO on the continuous tank: the tuned defaults of this pair.
# Whole episodes per batch (100 steps x 256 plants); observations scaled to about [-1, 1].
# Longer training measured worse (the squashed Gaussian over-saturates), so the budget is short
# and the learning rate anneals to ~0.
algo:
  total_frames: 600000
  num_envs: 256
  steps_per_batch: 100
  gamma: 0.99
  lr: 1.0e-3
  lr_end: 1.0e-5
  epochs: 10
  minibatch_size: 4096
  obs_scale: [0.2, 0.4, 0.2]
  eval_interval: 102400
