# @package _global_
# PPO on the continuous tank: whole episodes per batch (why each value: docs/tuning.md).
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
  # Tuned on the rewards in the plant's own units (the defaults calibrate their scale) and a
  # squashed Gaussian (the default is a clipped one).
  reward_scale: 1.0
  action_distribution: tanh_normal
  # A periodic evaluation every 2 batches: 9 points on the learning curve (frame 0 included)
  # instead of 4. Timed inside one run each (2-core machine, load 5): the evaluations took 7.0%
  # of the training time (9 x 0.24 s), against 4.2% with 102400 (5 x 0.27 s).
  eval_interval: 51200
# Checkpoints as often as before (by default one is taken at every periodic evaluation).
checkpoint_interval: 102400
