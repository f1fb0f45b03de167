# @package _global_
# PPO on the tank over a range of conditions: the defaults of this pair, chosen on the training
# distribution only (final evaluation on 200 drawn plants with a validation seed, eval.seed=7;
# never on the condition grid or the evaluation seed 1000). Whole episodes per batch (100 steps x
# 256 plants), the chapter tank's settings otherwise. The observation is [measured level, error,
# setpoint, 4 measurement changes, 4 inflows], scaled to about [-1, 1]; env.history_length or
# env.oracle_observation=true change its length: give algo.obs_scale of that length too.
# Tried (score on the validation draws, one seed; mpc 0.866, pid_tuned 0.804 there):
#   the history as raw levels 0.793; as changes (this) 0.839; 8 steps of history 0.794;
#   an error-integral input 0.829; hidden [128, 128] 0.829; 614,400 frames 0.811.
algo:
  total_frames: 1024000
  num_envs: 256
  steps_per_batch: 100
  gamma: 0.99
  lr: 1.0e-3
  lr_end: 1.0e-5
  epochs: 10
  minibatch_size: 2048
  obs_scale: [0.2, 0.4, 0.2, 2.0, 2.0, 2.0, 2.0, 0.5, 0.5, 0.5, 0.5]
  eval_interval: 204800
