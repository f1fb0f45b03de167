"""A swimming pool heated by a heat pump over one week of hourly steps: a long horizon.

    C dT/dt = (T_air(t) - T) / R + COP * P

The pool is open from 9 h to 21 h; water below 27 °C then costs comfort. Electricity is three
times dearer from 7 h to 23 h, and the water holds its heat for days, so the optimum heats at
night for the day after. The agents see the hour of the day (``features``): in an episode of
seven days the time through the episode alone does not tell them the tariff or the opening hours.
"""

from __future__ import annotations

import torch

from rl4eng.plants import Param, PhysicsPlant, register_plant


@register_plant
class Pool(PhysicsPlant):
    """C dT/dt = (T_air(t) - T) / R + COP * P over 168 hourly steps."""

    name = "pool"
    states = {"temperature": (15.0, 35.0)}
    actions = {"heat_pump": (0.0, 15.0)}
    units = {"temperature": "°C", "heat_pump": "kW"}
    measured = "temperature"
    starts = {"temperature": (24.0, 28.0)}
    dt = 3600.0
    horizon = 168
    substeps = 2
    pid_gains = (5.0, 5.0 / 36000.0, 0.0)
    dp_points = 801
    time_varying = True
    features = {"hour": (0.0, 24.0)}  # the agents see the time of day

    capacity = Param(58.0, "heat capacity of 50 m3 of water (kWh/K)", gt=0.0)
    resistance = Param(1.6, "thermal resistance to the air (K/kW)", gt=0.0)
    cop = Param(4.0, "heat pump's coefficient of performance", gt=0.0)
    setpoint = Param(28.0, "wanted temperature (°C)")
    night_price = Param(0.1, "cost of 1 kWh from 23 h to 7 h", low=0.0)
    day_price = Param(0.3, "cost of 1 kWh from 7 h to 23 h", low=0.0)
    comfort = Param(5.0, "cost per K squared below 27 °C while open", low=0.0)

    def _hour(self, t):
        return torch.remainder(torch.as_tensor(t, dtype=torch.float64), 24.0)

    def feature_values(self, state, p):
        return {"hour": self._hour(p.t)}

    def derivatives(self, state, action, p):
        temp = state["temperature"]
        hour = self._hour(p.t).to(temp.dtype)
        air = 14.0 + 6.0 * torch.sin((hour - 9.0) * (torch.pi / 12.0))
        heat = (air - temp) / p.resistance + p.cop * action["heat_pump"]
        return {"temperature": heat / p.capacity / 3600.0}

    def reward(self, state, action, next_state, p):
        temp, hour = next_state["temperature"], self._hour(p.t)
        open_ = (hour >= 9) & (hour < 21)
        price = torch.where((hour >= 7) & (hour < 23), p.day_price, p.night_price)
        cold = torch.where(open_, p.comfort * torch.clamp(27.0 - temp, min=0.0) ** 2, 0.0)
        return -cold - price * action["heat_pump"] - 0.01 * (temp - p.setpoint) ** 2
