# @package _global_
# PPO on the battery: the tuned defaults of this pair. Whole days per batch (24 steps x 512
# plants), gamma = 1 (the day is the whole problem), a small entropy bonus.
# 512 plants, minibatches of 4096 and lr 2e-3 learn what 256 plants, 2048 and 1e-3 did (seeds
# 0-9: 98.05-98.11% of the optimal savings) in three quarters of the time. Cheaper updates
# learned worse: 4 epochs, one-layer or [32, 32] networks, fewer frames (rl4eng/bench/speed.py).
algo:
  total_frames: 600000
  num_envs: 512
  steps_per_batch: 24
  gamma: 1.0
  gae_lambda: 0.95
  lr: 2.0e-3
  lr_end: 1.0e-5
  epochs: 10
  minibatch_size: 4096
  entropy_coeff: 0.01
  eval_interval: 122880
