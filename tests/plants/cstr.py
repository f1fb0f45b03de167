"""A jacketed CSTR with an exothermic reaction A -> B: concentration and temperature, nonlinear.

The classic model (Seborg et al., Process Dynamics and Control; constants per minute)::

    dC/dt = q/V (C_f - C) - k(T) C,                     k(T) = k0 exp(-E/(R T))
    dT/dt = q/V (T_f - T) + (-dH)/(rho c_p) k(T) C + UA/(V rho c_p) (T_c - T)

The coolant temperature T_c (K) is the actuator, within [285, 315] K. The setpoint, 350 K, is the
open-loop unstable steady state (C = 0.5 mol/L at T_c = 300 K): too warm and the reaction runs
away, too cool and it dies out. Arrhenius nonlinearity and a saturating jacket keep any PID off
the optimum.
"""

from __future__ import annotations

import torch

from rl4eng.plants import Param, PhysicsPlant, register_plant


@register_plant
class CSTR(PhysicsPlant):
    """A jacketed CSTR, exothermic A -> B, held at its unstable steady state by the coolant."""

    name = "cstr"
    states = {"concentration": (0.0, 1.0), "temperature": (300.0, 400.0)}
    actions = {"coolant_temperature": (285.0, 315.0)}
    units = {"concentration": "mol/L", "temperature": "K", "coolant_temperature": "K"}
    measured = "temperature"
    starts = {"concentration": (0.5, 0.95), "temperature": (320.0, 345.0)}
    dt = 15.0  # s
    horizon = 20  # 5 min
    substeps = 4
    pid_gains = (10.0, 10.0 / 120.0, 0.0)  # K/K; integral time 2 min
    dp_points = (101, 101)
    dp_action_points = 31

    flow = Param(100.0, "feed flow q (L/min)", gt=0.0)
    volume = Param(100.0, "reactor volume V (L)", gt=0.0)
    feed_concentration = Param(1.0, "feed concentration C_f (mol/L)", gt=0.0)
    feed_temperature = Param(350.0, "feed temperature T_f (K)", gt=0.0)
    rate_constant = Param(7.2e10, "pre-exponential factor k0 (1/min)", gt=0.0)
    activation = Param(8750.0, "activation temperature E/R (K)", gt=0.0)
    reaction_heat = Param(5e4, "heat of reaction -dH (J/mol)")
    heat_capacity = Param(239.0, "volumetric heat capacity rho c_p (J/(L K))", gt=0.0)
    heat_transfer = Param(5e4, "jacket heat transfer UA (J/(min K))", low=0.0)
    setpoint = Param(350.0, "reactor temperature wanted (K)")
    coolant_cost = Param(0.01, "weight of (T_c - 300 K)^2 in the cost", low=0.0)

    def derivatives(self, state, action, p):
        c, temp = state["concentration"], state["temperature"]
        rate = p.rate_constant * torch.exp(-p.activation / temp) * c  # mol/(L min)
        dilution = p.flow / p.volume
        jacket = (
            p.heat_transfer / (p.volume * p.heat_capacity) * (action["coolant_temperature"] - temp)
        )
        dc = dilution * (p.feed_concentration - c) - rate
        dtemp = (
            dilution * (p.feed_temperature - temp)
            + p.reaction_heat / p.heat_capacity * rate
            + jacket
        )
        return {"concentration": dc / 60.0, "temperature": dtemp / 60.0}  # per second

    def reward(self, state, action, next_state, p):
        error = next_state["temperature"] - p.setpoint
        return -(error**2) - p.coolant_cost * (action["coolant_temperature"] - 300.0) ** 2
