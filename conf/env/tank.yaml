# The tank plant. Every parameter and its default come from the env class TankLevelEnv
# (rl4eng/plants/tank/env.py); `python -m rl4eng.evaluate env=tank --cfg job` prints them all.
# Override any of them here or on the command line, e.g. env.setpoint=6.0.
defaults:
  - tank_schema
  - _self_
