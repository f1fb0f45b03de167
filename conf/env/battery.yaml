# The battery plant. Every parameter and its default come from the env class BatteryEnv
# (rl4eng/plants/battery/env.py); `python -m rl4eng.evaluate env=battery --cfg job` prints them all.
# Override any of them here or on the command line, e.g. env.capacity=13.5.
defaults:
  - battery_schema
  - _self_
