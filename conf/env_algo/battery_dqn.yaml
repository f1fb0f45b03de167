# @package _global_
# DQN on the battery: the tuned defaults of this pair (python -m rl4eng.bench quality measures them).
# gamma = 1: the day is the whole problem (its end is terminal), so nothing is discounted.
# 400,000 frames (epsilon over the first 160,000): five seeds 0.990-0.992 of the optimal savings,
# as 500,000 frames gave, in four fifths of the time. Fewer, larger gradient steps for the same
# samples per frame measured lower: 4 x 1024 0.981 (0.990 with tau 0.02), 2 x 2048 0.987.
algo:
  total_frames: 400000
  num_envs: 256
  steps_per_batch: 4
  gamma: 1.0
  hidden: [128, 128]
  lr: 1.0e-3
  lr_end: 1.0e-4
  batch_size: 512
  updates_per_batch: 8
  learning_starts: 5000
  epsilon: 1.0
  epsilon_end: 0.02
  epsilon_decay_frames: 160000
  eval_interval: 50000
