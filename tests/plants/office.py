"""An office cooled by a chiller over one day: a reverse-acting loop, a cost that bites late.

    C dT/dt = (T_out(t) - T) / R + gains(t) - COP * P

Outdoor air swings around 24 °C (31 °C at 15 h), people and computers add heat from 8 h to
18 h, and electricity costs ten times more from 8 h. Comfort costs only while the office is
occupied, so the optimum pre-cools the building's mass before 8 h, long before the cost it
saves. The author's PID cools (negative gains: more chiller lowers the temperature).
"""

from __future__ import annotations

import torch

from rl4eng.plants import Param, PhysicsPlant, register_plant


@register_plant
class Office(PhysicsPlant):
    """C dT/dt = (T_out(t) - T) / R + gains(t) - COP * P over one day of 15-min steps."""

    name = "office"
    states = {"temperature": (14.0, 34.0)}
    actions = {"chiller": (0.0, 3.0)}
    units = {"temperature": "°C", "chiller": "kW"}
    measured = "temperature"
    starts = {"temperature": (23.0, 28.0)}
    dt = 900.0
    horizon = 96
    substeps = 2
    pid_gains = (-0.8, -1.0 / 3600.0, 0.0)  # cooling: reverse-acting
    dp_points = 1001
    mpc_points = 251
    time_varying = True

    capacity = Param(2.0, "heat capacity of the building's mass and air (kWh/K)", gt=0.0)
    resistance = Param(4.0, "thermal resistance to outside (K/kW)", gt=0.0)
    cop = Param(3.0, "chiller's coefficient of performance", gt=0.0)
    gains = Param(5.0, "heat from people and computers, 8 h to 18 h (kW)", low=0.0)
    setpoint = Param(22.0, "wanted temperature (°C)")
    night_price = Param(0.04, "cost of 1 kW over one step before 8 h", low=0.0)
    day_price = Param(0.4, "cost of 1 kW over one step from 8 h", low=0.0)
    comfort = Param(1.0, "cost per K squared above 25 °C while occupied", low=0.0)

    def _occupied(self, t):
        hour = t * 0.25
        return (hour >= 8) & (hour < 18)

    def _outdoor(self, t):
        hour = t * 0.25
        return 24.0 + 7.0 * torch.sin((hour - 9.0) * (torch.pi / 12.0))

    def derivatives(self, state, action, p):
        temp = state["temperature"]
        t = torch.as_tensor(p.t, dtype=temp.dtype, device=temp.device)
        gains = torch.where(self._occupied(t), p.gains, 0.0)
        heat = (self._outdoor(t) - temp) / p.resistance + gains - p.cop * action["chiller"]
        return {"temperature": heat / p.capacity / 3600.0}

    def reward(self, state, action, next_state, p):
        temp = next_state["temperature"]
        hot = torch.clamp(temp - 25.0, min=0.0) ** 2
        price = torch.where(torch.as_tensor(p.t) < 32, p.night_price, p.day_price)
        penalty = torch.where(self._occupied(torch.as_tensor(p.t)), p.comfort * hot, 0.0)
        return -penalty - price * action["chiller"] - 0.01 * (temp - p.setpoint) ** 2
