"""A room with an electric heater and a ventilation fan: a plant of two actuators.

    C dT/dt = P - (T - T_out) / R - g f (T - T_out)

The fan (a share f of its full speed, conductance g) brings in outdoor air. The cost of a step is
the squared distance to the wanted temperature plus the heater's and the fan's electricity. The
author's PID drives the heater and keeps the fan off (``pid_actuator``, ``pid_hold``); the optimum
and the agents use both, and the fan only pays off in a room that starts too warm.
"""

from __future__ import annotations

from rl4eng.plants import Param, PhysicsPlant, register_plant


@register_plant
class VentRoom(PhysicsPlant):
    """A room with a heater and a ventilation fan that brings in outdoor air."""

    name = "vent_room"
    states = {"temperature": (5.0, 35.0)}
    actions = {"heater_power": (0.0, 3.0), "fan": (0.0, 1.0)}
    units = {"temperature": "°C", "heater_power": "kW", "fan": "share"}
    measured = "temperature"
    starts = {"temperature": (12.0, 28.0)}
    dt = 300.0
    horizon = 48
    pid_gains = (1.0, 1.0 / 1800.0, 0.0)
    pid_actuator = "heater_power"  # the fan is held at its low bound, off (pid_hold)
    dp_points = 301
    mpc_points = 151

    capacity = Param(0.5, "heat capacity (kWh/K)", gt=0.0)
    resistance = Param(10.0, "thermal resistance to outside (K/kW)", gt=0.0)
    fan_conductance = Param(0.5, "heat carried out by the fan at full speed (kW/K)", low=0.0)
    outdoor = Param(5.0, "outdoor temperature (°C)")
    setpoint = Param(21.0, "wanted temperature (°C)")
    energy_price = Param(0.3, "cost of 1 kW for a step", low=0.0)
    fan_price = Param(0.05, "cost of the fan at full speed for a step", low=0.0)

    def derivatives(self, state, action, p):
        t = state["temperature"]
        loss = (t - p.outdoor) / p.resistance + p.fan_conductance * action["fan"] * (t - p.outdoor)
        return {"temperature": (action["heater_power"] - loss) / p.capacity / 3600.0}

    def reward(self, state, action, next_state, p):
        error = next_state["temperature"] - p.setpoint
        return -(error**2) - p.energy_price * action["heater_power"] - p.fan_price * action["fan"]
