# @package _global_
# PPO on the continuous tank: the tuned defaults of this pair.
# Whole episodes per batch (100 steps x 256 plants); observations scaled to about [-1, 1].
# Minibatches of 2048 (120 gradient steps per batch): 4096 left two of five seeds at 0.992.
# The learning rate anneals to ~0 over the budget. 409,600 frames (16 batches): five seeds
# measured 0.996-0.999, as good as 600,000 frames, in two thirds of the time.
algo:
  total_frames: 409600
  num_envs: 256
  steps_per_batch: 100
  gamma: 0.99
  lr: 1.0e-3
  lr_end: 1.0e-5
  epochs: 10
  minibatch_size: 2048
  obs_scale: [0.2, 0.4, 0.2]
  eval_interval: 102400
