# @package _global_
# PPO on the tank over a range of conditions: the defaults of this pair, chosen on the training
# distribution only (final evaluation on 200 drawn plants with a validation seed, eval.seed=7;
# never on the condition grid or the evaluation seed 1000). Whole episodes per batch (100 steps x
# 256 plants), the chapter tank's settings otherwise. The observation is [measured level, error,
# setpoint, 4 measurement changes, 4 inflows, and (env.observer) the Kalman filter's filtered
# error, estimated extra inflow and steady-state inflow], scaled to about [-1, 1]; another
# env.history_length, env.observer or env.oracle_observation changes its length: give
# algo.obs_scale of that length too (a wrong length is refused). docs/experiments/2026-12-tuning.md has the numbers.
# Seeds 0-4 on the validation draws (mpc 0.866, pid_tuned 0.804 there):
#   without the observer, 1,024,000 frames, no gradient clipping 0.827 (0.818-0.839);
#   observer 0.835 (0.787-0.853); observer + max_grad_norm 0.5 0.839 (0.827-0.851);
#   observer + max_grad_norm 0.5, 768,000 frames 0.833 (0.811-0.857), a quarter less time;
#   + the feedforward actor (algo.model=feedforward, rl4eng/plants/tank_varying/models.py: mean
#     inflow = the observer's steady-state inflow + a learnt feedback; feedback=free) 0.840
#     (0.800-0.854); + that feedback as the filtered error x a learnt gain (feedback=error_gain:
#     offset-free by construction) 0.868 (0.864-0.870);
#   + that gain constrained to act against the error (feedback=corrective_gain: softplus of the
#     network's output; this) 0.870 (0.867-0.871); 512,000 frames 0.869 (0.866-0.871).
# On the noise-free draws (mpc 0.997): error gain 0.989 (0.979-0.993), + corrective gain (this)
# 0.993 (0.991-0.993); the free gain of seed 0 eased the inflow in early on large falling
# starts, and at 1,024,000 frames turned positive there (the tank filled to the rim: -6.38).
# The actor needs the observer (env.observer=false: also give algo.model=mlp and an
# algo.obs_scale of 11 entries).
env:
  observer: true
algo:
  model: feedforward
  model_kwargs:
    feedback: corrective_gain
  total_frames: 768000
  num_envs: 256
  steps_per_batch: 100
  gamma: 0.99
  lr: 1.0e-3
  lr_end: 1.0e-5
  epochs: 10
  minibatch_size: 2048
  max_grad_norm: 0.5
  obs_scale: [0.2, 0.4, 0.2, 2.0, 2.0, 2.0, 2.0, 0.5, 0.5, 0.5, 0.5, 0.4, 2.0, 1.0]
  # Tuned on the rewards in the plant's own units (the defaults calibrate their scale) and a
  # squashed Gaussian (the default is a clipped one).
  reward_scale: 1.0
  action_distribution: tanh_normal
  eval_interval: 256000
