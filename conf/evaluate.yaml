# python -m rl4eng.evaluate: every baseline of a plant against its exact optimum, on the
# standard paired evaluation set. Add checkpoint=PATH to put a trained agent beside them.
defaults:
  - evaluate_schema
  - env: tank
  # A named set of conditions to judge on instead (conditions=tank_grid: conf/conditions/).
  - conditions: null
  - _self_

hydra:
  run:
    dir: outputs/evaluate/${hydra:runtime.choices.env}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    # The job (and its log file, evaluate.log) is named here: Hydra would name it after the
    # module of the task function, rl4eng.evaluate.cli.
    name: evaluate
    chdir: false
  job_logging:
    handlers:
      file:
        # The job log (train.log) is appended to, never through a symbolic link at its name.
        class: rl4eng.run.logs.NoFollowFileHandler
