# @package _global_
# DQN planning with a learnt terminal value on the battery with real day-ahead prices, the agent
# for env.price_info=day_ahead: `python -m rl4eng.train env=battery_market algo=dqn
# env.price_info=day_ahead env_algo=battery_market_dqn_plan` (selecting this file in place of
# conf/env_algo/battery_market_dqn.yaml). Chosen on the validation split (2023, DE-LU, seeds 0-4),
# never on the test split: docs/experiments/2026-12-tuning.md, battery_market.
# The Q-network (algo.model=afterstate_plan: PlanAfterstateQNet, rl4eng/plants/battery_market/)
# is the exact DP over the 24 published hours plus a terminal value of the charge left at the
# horizon's end, learnt by TD twice over: through DQN's loss, and by its own target for every
# charge (the network's value of the state 25 hours later in the same episode; terminal_td).
# Untrained it is a 25 h MPC; what the learning adds is measured with algo.model_kwargs.hours=23
# (then the untrained network is exactly the 24 h `mpc`). In past mode its learning lowers the
# score below its untrained start (the ridge-forecast MPC): there the plain default is the agent.
env:
  reward: savings
checkpoint_interval: 51200
algo:
  model: afterstate_plan
  model_kwargs:
    segments: 0
    hours: 0
    terminal_td: true
  total_frames: 51200
  num_envs: 256
  steps_per_batch: 4
  gamma: 1.0
  hidden: [128, 128]
  lr: 1.0e-3
  lr_end: 1.0e-4
  batch_size: 512
  buffer_size: 51200
  tau: 0.01
  updates_per_batch: 16
  learning_starts: 5000
  epsilon: 1.0
  epsilon_end: 0.02
  epsilon_decay_frames: 60000
  eval_interval: 25600
  # Tuned on the observation and rewards in the plant's own units (the defaults calibrate both).
  obs_norm: false
  reward_scale: 1.0
