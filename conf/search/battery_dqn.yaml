# @package _global_
# Optuna search over the DQN hyperparameters on the battery (the `sweep` extra):
#   python -m rl4eng.train -m +search=battery_dqn
#   python -m rl4eng.train -m +search=battery_dqn hydra.sweeper.n_trials=50 algo.total_frames=200000
#   python -m rl4eng.train -m +search=battery_dqn hydra/launcher=joblib hydra.sweeper.n_jobs=2
# Each trial is one ordinary training run (its own folder with results.json); Optuna maximises the
# score the run returns: the agent's score at its last periodic evaluation, on validation starts
# (0 = hold, 1 = optimum), never on the final table's evaluation starts.
# A trial that fails leaves failed.json in its folder and counts as a failed trial; the study goes
# on. The best parameters are written to optimization_results.yaml in the sweep folder; read the
# trials with `python -m rl4eng.report <sweep folder>` (one row per tried configuration).
#
# The winner is slightly optimistic on the validation starts it was picked on: check it with fresh
# seeds (seed=10,11,12,13,14) and the final table before putting it in conf/env_algo/battery_dqn.yaml.
defaults:
  - override /env: battery
  - override /algo: dqn
  - override /hydra/sweeper: optuna
  - override /hydra/sweeper/sampler: tpe
  - _self_

progress: false
eval:
  plots: false

hydra:
  sweep:
    dir: outputs/search/battery_dqn/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_battery_dqn_seed${seed}
  sweeper:
    direction: maximize
    study_name: battery_dqn
    # Total trials, and trials handed to the launcher at once (run in parallel by hydra/launcher=joblib).
    n_trials: 20
    n_jobs: 1
    # A failed trial (failed.json) is recorded as failed and the study goes on.
    max_failure_rate: 1.0
    sampler:
      # Fixed, so the same command proposes the same trials.
      seed: 0
      n_startup_trials: 8
    # The search space (Hydra's sweep syntax: interval = continuous, tag(log, ...) = log scale,
    # choice = categorical). Add or drop any `algo.*` key of `--cfg job`; a key given on the
    # command line (e.g. algo.lr=3e-4) is fixed instead of searched.
    params:
      # Adam learning rate.
      algo.lr: tag(log, interval(1e-4, 3e-3))
      # Polyak rate of the soft target update.
      algo.tau: tag(log, interval(0.002, 0.05))
      # Hidden layer sizes of the Q-network (two layers of equal width).
      algo.hidden: choice("[64,64]", "[128,128]", "[256,256]")
      # Minibatch size of each update.
      algo.batch_size: choice(64, 128, 256)
      # Frames over which epsilon decays from 1 to epsilon_end.
      algo.epsilon_decay_frames: choice(10000, 20000, 40000)
      # Discount factor (the battery day is 24 steps).
      algo.gamma: choice(0.95, 0.99, 1.0)
