"""A town's water tower over one day: a pump fills it, the town draws from it, most at two peaks.

    A dh/dt = q - d(t)

The town draws 60 m3/h, 400 m3/h from 7 h to 9 h and 350 m3/h from 19 h to 21 h, more than the
pump's 200 m3/h. Below 2 m of water the pressure in the mains is too low, which costs 100 per m
squared per step, against at most 1.5 for a step of full pumping: pumping costs the energy to
lift the water (25 m to the tower's floor plus the level), three times dearer from 6 h. The
optimum fills the tower at night for the morning peak and again by day for the evening one: a
rare, steep cost, and random actions 19 times costlier than the operators' PID.
"""

from __future__ import annotations

import torch

from rl4eng.plants import Param, PhysicsPlant, register_plant


@register_plant
class WaterTower(PhysicsPlant):
    """A dh/dt = q - d(t) over one day of 15-min steps."""

    name = "water_tower"
    states = {"level": (0.0, 8.0)}
    actions = {"pump": (0.0, 200.0)}
    units = {"level": "m", "pump": "m3/h"}
    measured = "level"
    starts = {"level": (3.0, 6.0)}
    dt = 900.0
    horizon = 96
    pid_gains = (80.0, 80.0 / 3600.0, 0.0)
    dp_points = 801
    mpc_points = 201
    time_varying = True

    area = Param(150.0, "the tower's cross-section (m2)", gt=0.0)
    base = Param(60.0, "the town's draw outside the peaks (m3/h)", low=0.0)
    morning = Param(400.0, "the draw from 7 h to 9 h (m3/h)", low=0.0)
    evening = Param(350.0, "the draw from 19 h to 21 h (m3/h)", low=0.0)
    lift = Param(25.0, "height from the well to the tower's floor (m)", low=0.0)
    efficiency = Param(0.7, "the pump's efficiency", gt=0.0, high=1.0)
    night_price = Param(0.08, "cost of 1 kWh before 6 h", low=0.0)
    day_price = Param(0.25, "cost of 1 kWh from 6 h", low=0.0)
    pressure = Param(100.0, "cost per m squared of water below 2 m, per step", low=0.0)
    setpoint = Param(5.0, "the operators' usual level (m)")

    def _draw(self, t, p):
        hour = torch.as_tensor(t) * 0.25
        draw = torch.where((hour >= 7) & (hour < 9), p.morning, p.base)
        return torch.where((hour >= 19) & (hour < 21), p.evening, draw)

    def derivatives(self, state, action, p):
        flow = action["pump"] - self._draw(p.t, p)  # m3/h
        return {"level": flow / p.area / 3600.0}

    def reward(self, state, action, next_state, p):
        level = next_state["level"]
        head = p.lift + state["level"]
        kwh = 1000.0 * 9.81 * head * action["pump"] / 3600.0 / p.efficiency / 1000.0 * 0.25
        price = torch.where(torch.as_tensor(p.t) < 24, p.night_price, p.day_price)
        low = torch.clamp(2.0 - level, min=0.0) ** 2
        return -p.pressure * low - price * kwh - 0.01 * (level - p.setpoint) ** 2
