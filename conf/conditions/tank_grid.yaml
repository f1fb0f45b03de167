# The held-out condition grid of the tank: fixed plants, each its own, all on the same paired
# starts. python -m rl4eng.evaluate checkpoint=RUN conditions=tank_grid
# Write your own set in a yaml next to this one (conditions=<file name>).
defaults:
  - conditions_schema
  - _self_

name: tank_grid
# Every condition: the agent's training env, with any training distribution switched off.
base:
  setpoint_range: null
  outlet_coefficient_range: null
  area_range: null
  measurement_noise_std_range: null
  inflow_disturbance_std_range: null
  setpoint_step_share: 0.0
# One condition for each combination (18), the chapter's plant (area 1 m^2) otherwise.
grid:
  setpoint: [3.0, 5.0, 7.0]
  outlet_coefficient: [0.4, 0.5, 0.6]
  measurement_noise_std: [0.0, 0.1]
short_names:
  setpoint: sp
  outlet_coefficient: k
  measurement_noise_std: noise
extra:
  # the setpoint steps from 4 m to 7 m halfway through the episode
  setpoint_step:
    setpoint: 4.0
    setpoint_steps: [[50, 7.0]]
  # a random extra inflow of std 0.1 m^3/s at every step
  inflow_disturbance:
    inflow_disturbance_std: 0.1
  # outside the training ranges (area in [0.7, 1.5] m^2)
  area_2:
    area: 2.0
figure: ["sp=7 k=0.4 noise=0", "sp=3 k=0.6 noise=0.1", "setpoint_step", "area_2"]
