# @package _global_
# PPO on the battery with real day-ahead prices. Chosen on the validation split (2023, 100
# periodic episodes; seed 0), never on the test split: scaled rewards, gamma 0.995 and
# lambda 0.9, validation score 0.47 (still rising at the end). Tried: gamma 0.99, lambda 0.95
# 0.42; lr 3e-4 without entropy 0.29; lr 2e-3 0.46; minibatches of 2048 0.51 but 1.8x the time,
# over the 60 s a default run may take. 430,080 frames (7 batches of evaluations; 0.42 there in
# the same run) keep the whole command near 60 s on this shared machine.
env:
  reward: scaled
algo:
  total_frames: 430080
  num_envs: 512
  steps_per_batch: 24
  gamma: 0.995
  gae_lambda: 0.9
  lr: 1.0e-3
  lr_end: 1.0e-5
  epochs: 10
  minibatch_size: 4096
  entropy_coeff: 0.01
  hidden: [128, 128]
  eval_interval: 61440
