"""The shipped tank (``env=tank``) declared from its physics: its optimum is the tank's own DP.

``dh/dt = (F_in - k sqrt(h)) / A``, one explicit-Euler step per control step of 0.5 s (as
:func:`rl4eng.plants.tank.physics.tank_dynamics`), the level clipped to [0, 10] m, the reward
``-(h' - setpoint)^2 - 0.01 F_in^2``. ``tests/test_physics.py`` checks that control's DP on this
declaration gives the shipped tank DP's optimal mean return to 1e-4.
"""

from __future__ import annotations

import torch

from rl4eng.plants import Param, PhysicsPlant, register_plant


@register_plant
class TankFromPhysics(PhysicsPlant):
    """The chapter's tank: keep the level at a setpoint with the inlet flow."""

    name = "tank_physics"
    states = {"level": (0.0, 10.0)}
    actions = {"inflow": (0.0, 2.0)}
    units = {"level": "m", "inflow": "m³/s"}
    measured = "level"
    starts = {"level": (1.0, 9.0)}
    dt = 0.5
    horizon = 100
    integrator = "euler"
    substeps = 1
    pid_gains = (0.8, 0.1, 0.2)  # the chapter's
    dp_points = 2001  # the shipped tank DP's grid

    area = Param(1.0, "cross-section A (m²)", gt=0.0)
    outlet_coefficient = Param(0.5, "outlet coefficient k (m^2.5/s)", gt=0.0)
    setpoint = Param(5.0, "wanted level (m)")
    inflow_penalty = Param(0.01, "weight of F_in² in the reward", low=0.0)

    def derivatives(self, state, action, p):
        outflow = p.outlet_coefficient * torch.sqrt(state["level"].clamp(min=0.0))
        return {"level": (action["inflow"] - outflow) / p.area}

    def reward(self, state, action, next_state, p):
        error = next_state["level"] - p.setpoint
        return -(error**2) - p.inflow_penalty * action["inflow"] ** 2
