# @package _global_
# PPO on the continuous tank: whole episodes per batch (why each value: docs/experiments/2026-12-tuning.md).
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
  # every 2 batches: 9 points on the learning curve for a few % of the training time
  # (measured: docs/experiments/2026-12-performance.md, "Periodic evaluations of tank PPO")
  eval_interval: 51200
# one checkpoint every 4 batches, not one at each periodic evaluation (the default)
checkpoint_interval: 102400
