# @package _global_
# DQN on the battery with real day-ahead prices. Chosen on the validation split (2023, 100
# periodic episodes; seed 0), never on the test split. Rewards scaled by each episode's price
# level (env.reward=scaled; judged in dollars) and a replay buffer that holds every transition
# of the run: validation score 0.62 (0.61 at the end). Tried, each one change from this: the
# chapter's cost reward 0.12 (peak 0.49, then falling); the savings reward 0.55 with the default
# 100k buffer, 0.60 with 500k; scaled with 100k 0.47; gamma 0.95 0.48, 0.995 0.61; lr 5e-4 0.46;
# Huber loss 0.58; 4 steps of 1024 0.59; epsilon over 100k frames 0.61; 800k frames 0.57; a
# [256, 256] network 0.58-0.61 in twice the time.
env:
  reward: scaled
algo:
  total_frames: 500000
  num_envs: 256
  steps_per_batch: 4
  gamma: 0.99
  hidden: [128, 128]
  lr: 1.0e-3
  lr_end: 1.0e-4
  batch_size: 512
  buffer_size: 500000
  updates_per_batch: 8
  learning_starts: 5000
  epsilon: 1.0
  epsilon_end: 0.02
  epsilon_decay_frames: 200000
  eval_interval: 50000
