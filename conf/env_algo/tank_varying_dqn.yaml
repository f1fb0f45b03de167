# @package _global_
# DQN on the tank over a range of conditions: the chapter's five flow rates (DQN needs discrete
# actions), the chapter tank's DQN settings with twice the frames and a longer exploration, and
# PPO's observation here: the Kalman filter's estimates (env.observer) and the same scale.
# Seeds 0-4 on the training distribution (validation seed 7; pid_tuned 0.803, mpc 0.869 there):
# without observer and scale 0.757 (0.706-0.802); the scale alone 0.741 (seed 0, where without
# it 0.779); observer + scale (this) 0.816 (0.772-0.851).
env:
  action_mode: discrete
  observer: true
algo:
  total_frames: 600000
  num_envs: 256
  steps_per_batch: 4
  gamma: 0.99
  hidden: [128, 128]
  lr: 1.0e-3
  lr_end: 1.0e-4
  batch_size: 512
  buffer_size: 100000
  tau: 0.01
  updates_per_batch: 4
  learning_starts: 5000
  epsilon: 1.0
  epsilon_end: 0.02
  epsilon_decay_frames: 200000
  eval_interval: 100000
  obs_scale: [0.2, 0.4, 0.2, 2.0, 2.0, 2.0, 2.0, 0.5, 0.5, 0.5, 0.5, 0.4, 2.0, 1.0]
  # Tuned on the observation and rewards in the plant's own units (the defaults calibrate both).
  obs_norm: false
  reward_scale: 1.0
