"""A heated room: one temperature, a heater that saturates, electricity dearer in the evening peak.

Lumped thermal model (one air-and-furniture node)::

    C dT/dt = P - (T - T_out) / R

with C the heat capacity (kWh/K), R the thermal resistance to outside (K/kW) and P the heater's
power (kW). The heater saturates at 3 kW; holding 21 °C against 5 °C outside takes 1.6 kW, so a
cold start needs the full power for a while. Electricity costs more in the last two hours (the
evening peak): the optimum then holds the room a little cooler and lets it cool at the end. A PID
that tracks the temperature cannot know the tariff.
"""

from __future__ import annotations

import torch

from rl4eng.plants import Param, PhysicsPlant, register_plant


@register_plant
class HeatedRoom(PhysicsPlant):
    """A room with an electric heater: C dT/dt = P - (T - T_out) / R."""

    name = "heated_room"
    states = {"temperature": (5.0, 30.0)}
    actions = {"heater_power": (0.0, 3.0)}
    units = {"temperature": "°C", "heater_power": "kW"}
    measured = "temperature"
    starts = {"temperature": (12.0, 20.0)}
    dt = 300.0  # s per control step
    horizon = 48  # 4 h
    substeps = 1  # RK4 over 5 min of a 5 h time constant: one step is exact to 1e-6 K
    pid_gains = (1.0, 1.0 / 1800.0, 0.0)  # kW/K; integral time 30 min
    dp_points = 2001
    mpc_points = 501  # one 12-step window solved per step: a coarser grid

    capacity = Param(0.5, "heat capacity of air and furniture (kWh/K)", gt=0.0)
    resistance = Param(10.0, "thermal resistance to outside (K/kW)", gt=0.0)
    outdoor = Param(5.0, "outdoor temperature (°C)")
    setpoint = Param(21.0, "wanted temperature (°C)")
    energy_price = Param(0.3, "cost of 1 kW over one step off-peak, in reward units", low=0.0)
    peak_price = Param(3.0, "cost of 1 kW over one step in the peak (the last 2 h)", low=0.0)
    time_varying = True  # the tariff reads the step p.t

    def derivatives(self, state, action, p):
        heat_loss = (state["temperature"] - p.outdoor) / p.resistance  # kW
        return {"temperature": (action["heater_power"] - heat_loss) / p.capacity / 3600.0}

    def reward(self, state, action, next_state, p):
        error = next_state["temperature"] - p.setpoint
        price = torch.where(p.t >= 24, p.peak_price, p.energy_price)
        return -(error**2) - price * action["heater_power"]
