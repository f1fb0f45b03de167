"""Two tanks in cascade: a pump fills the upper tank, which drains into the lower one (Torricelli).

::

    A_1 dh_1/dt = q - a_1 sqrt(2 g h_1)
    A_2 dh_2/dt = a_1 sqrt(2 g h_1) - a_2 sqrt(2 g h_2)

The lower level h_2 is controlled with the pump flow q (L/s, at most 40 L/s); the upper tank is a
lag in between that the controller does not measure, and it spills at its 2 m rim. The square-root
outflows make the plant nonlinear, and pumping costs energy.
"""

from __future__ import annotations

import torch

from rl4eng.plants import Param, PhysicsPlant, register_plant

GRAVITY = 9.81  # m/s^2


@register_plant
class TwoTanks(PhysicsPlant):
    """Two tanks in cascade: the pump fills tank 1, tank 1 drains into tank 2."""

    name = "two_tanks"
    states = {"level_1": (0.0, 2.0), "level_2": (0.0, 2.0)}
    actions = {"pump_flow": (0.0, 40.0)}
    units = {"level_1": "m", "level_2": "m", "pump_flow": "L/s"}
    measured = "level_2"
    starts = {"level_1": (0.0, 1.5), "level_2": (0.0, 1.5)}
    dt = 30.0  # s
    horizon = 20  # 10 min
    substeps = 2
    pid_gains = (40.0, 40.0 / 400.0, 0.0)  # (L/s)/m; integral time 400 s
    dp_points = (101, 101)
    dp_action_points = 31

    area_1 = Param(1.0, "cross-section of tank 1 (m²)", gt=0.0)
    area_2 = Param(1.0, "cross-section of tank 2 (m²)", gt=0.0)
    outlet_1 = Param(0.005, "outlet area of tank 1 (m²)", gt=0.0)
    outlet_2 = Param(0.005, "outlet area of tank 2 (m²)", gt=0.0)
    setpoint = Param(1.0, "wanted level of tank 2 (m)")
    pump_cost = Param(1e-4, "weight of the squared pump flow (per (L/s)²)", low=0.0)

    def derivatives(self, state, action, p):
        flow_12 = p.outlet_1 * torch.sqrt(2 * GRAVITY * state["level_1"].clamp(min=0.0))
        flow_out = p.outlet_2 * torch.sqrt(2 * GRAVITY * state["level_2"].clamp(min=0.0))
        pump = action["pump_flow"] / 1000.0  # m^3/s
        return {"level_1": (pump - flow_12) / p.area_1, "level_2": (flow_12 - flow_out) / p.area_2}

    def reward(self, state, action, next_state, p):
        error = next_state["level_2"] - p.setpoint
        return -(error**2) - p.pump_cost * action["pump_flow"] ** 2
