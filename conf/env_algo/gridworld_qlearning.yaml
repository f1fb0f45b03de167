# @package _global_
# Tabular Q-learning on the grid world: the chapter's alpha 0.1, epsilon 0.1, gamma 0.99,
# with 64 walkers in parallel.
algo:
  total_frames: 20000
  num_envs: 64
  steps_per_batch: 1
  gamma: 0.99
  alpha: 0.1
  alpha_end: 0.1
  epsilon: 0.1
  epsilon_end: 0.1
  eval_interval: 2000
