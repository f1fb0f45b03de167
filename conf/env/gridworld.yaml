# The gridworld plant. Every parameter and its default come from the env class GridWorldEnv
# (rl4eng/plants/gridworld/env.py); `python -m rl4eng.evaluate env=gridworld --cfg job` prints them all.
# Override any of them here or on the command line, e.g. env.max_steps=50.
defaults:
  - gridworld_schema
  - _self_
