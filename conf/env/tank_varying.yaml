# The tank over a range of conditions: the chapter's tank with its training distribution on.
# Every parameter and its default come from the env class (rl4eng/plants/tank_varying/env.py);
# `python -m rl4eng.evaluate env=tank_varying --cfg job` prints them all. Every bound is an
# override, e.g. env.setpoint_range=[3,7]; env.area_range=null fixes the area at env.area.
defaults:
  - tank_varying_schema
  - _self_
