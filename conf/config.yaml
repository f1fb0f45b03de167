# python -m rl4eng.train: train an agent on a plant, then compare it on the standard paired
# evaluation set with every baseline and the exact optimum.
#   python -m rl4eng.train env=battery algo=dqn seed=0
defaults:
  - train_schema
  - env: battery
  - algo: dqn
  - logger: csv
  # The tuned settings of one (env, algo) pair, e.g. conf/env_algo/battery_dqn.yaml.
  - optional env_algo: ${env}_${algo}
  - _self_

hydra:
  run:
    dir: outputs/train/${hydra:runtime.choices.env}_${hydra:runtime.choices.algo}/${rl4eng_seeds:${seed},${seeds}}_${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra:runtime.choices.env}_${hydra:runtime.choices.algo}_${rl4eng_seeds:${seed},${seeds}}
  job:
    chdir: false
  job_logging:
    handlers:
      file:
        # The job log (train.log) is appended to, never through a symbolic link at its name.
        class: rl4eng.run.logs.NoFollowFileHandler
  callbacks:
    # A multirun whose jobs failed ends with one line naming them and exit status 1.
    sweep_failures:
      _target_: rl4eng.sweeps.SweepFailures
