# @package _global_
# DQN on the battery with real day-ahead prices: chosen on the validation split (2023), never on
# the test split (why each value and what else was tried: docs/experiments/2026-12-tuning.md, battery_market).
# The afterstate network (algo.model=afterstate: rl4eng/plants/battery_market/models.py) computes
# the hour's savings from the observation, so the reward is the savings in $ (reward=savings).
# Not the default, on purpose: DQN planning over the prices the observation holds with a learnt
# terminal value (algo.model=afterstate_plan) starts as an MPC, and what its learning adds is
# small: in past mode it lowers the score below that start; in day_ahead mode, the preset
# env_algo=battery_market_dqn_plan (conf/env_algo/battery_market_dqn_plan.yaml) is the agent
# (docs/results/markets.md reports it, and what of it is learnt, as its own rows).
env:
  reward: savings
# the replay buffer is most of a checkpoint (150 MB): one at the end, not one per evaluation
checkpoint_interval: 153600
algo:
  model: afterstate
  model_kwargs:
    segments: 0
  total_frames: 153600
  num_envs: 256
  steps_per_batch: 4
  gamma: 0.99
  hidden: [128, 128]
  lr: 1.0e-3
  lr_end: 1.0e-4
  batch_size: 512
  buffer_size: 153600
  tau: 0.01
  updates_per_batch: 16
  learning_starts: 5000
  epsilon: 1.0
  epsilon_end: 0.02
  epsilon_decay_frames: 60000
  eval_interval: 51200
  # Tuned on the observation and rewards in the plant's own units (the defaults calibrate both).
  obs_norm: false
  reward_scale: 1.0
