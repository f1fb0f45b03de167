# @package _global_
# Tabular Q-learning on the battery: the tuned defaults of this pair.
# 21 charge bins (0.5 kWh): finer bins alias less but see each state less often; 21 measured
# best of 11, 21, 26, 51 and 101. A pessimistic initial value (-5 $, worse than any day) keeps
# the greedy policy off actions it never tried; epsilon and alpha decay over the run.
env:
  n_charge_bins: 21
algo:
  total_frames: 3000000
  num_envs: 1024
  steps_per_batch: 24
  gamma: 1.0
  alpha: 0.5
  alpha_end: 0.01
  alpha_decay_frames: 3000000
  epsilon: 1.0
  epsilon_end: 0.05
  epsilon_decay_frames: 2000000
  initial_value: -5.0
  eval_interval: 500000
