# @package _global_
# DQN on the battery with real day-ahead prices: chosen on the validation split (2023), never on
# the test split (why each value and what else was tried: docs/tuning.md, battery_market).
# The afterstate network (rl4eng/plants/battery_market/afterstate.py) computes the hour's
# savings from the observation, so the reward is the savings in $ (reward=savings).
# afterstate_plan: DQN learning the terminal value of a 24 h plan (an MPC with a learnt terminal
# value, trained by TD): the value after the action is the exact DP over the next hours' prices
# the observation holds (day_ahead: published; past: the ridge forecast mpc_forecast plans on),
# plus a learnt value of the charge left after them. On validation it scores what its untrained
# start (the plan alone) scores: the TD-learnt terminal value added nothing measurable.
env:
  reward: savings
# the replay buffer is most of a checkpoint: one at the end, not one per evaluation
checkpoint_interval: 51200
algo:
  afterstate: true
  afterstate_plan: true
  total_frames: 51200
  num_envs: 256
  steps_per_batch: 4
  # undiscounted, like the DP inside the network and the objective (one week's savings)
  gamma: 1.0
  hidden: [128, 128]
  lr: 1.0e-3
  lr_end: 1.0e-4
  batch_size: 512
  buffer_size: 51200
  updates_per_batch: 16
  learning_starts: 5000
  epsilon: 1.0
  epsilon_end: 0.02
  epsilon_decay_frames: 60000
  eval_interval: 25600
