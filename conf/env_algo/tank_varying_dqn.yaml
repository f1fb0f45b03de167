# @package _global_
# DQN on the tank over a range of conditions: the chapter's five flow rates (DQN needs discrete
# actions), the chapter tank's DQN settings with twice the frames and a longer exploration
# (one try: 0.779 on the training distribution, validation seed 7, where pid_tuned scores 0.803
# and mpc 0.869; DQN has no observation scaling, so the small measurement changes of the
# history reach its network unscaled).
env:
  action_mode: discrete
algo:
  total_frames: 600000
  num_envs: 256
  steps_per_batch: 4
  gamma: 0.99
  hidden: [128, 128]
  lr: 1.0e-3
  lr_end: 1.0e-4
  batch_size: 512
  updates_per_batch: 4
  learning_starts: 5000
  epsilon: 1.0
  epsilon_end: 0.02
  epsilon_decay_frames: 200000
  eval_interval: 100000
