"""The stock of one product in a warehouse, counted once a day: discrete-time physics.

    stock[t + 1] = stock[t] + order[t] - demand(t),    demand(t) = d (1 + a sin(2 pi (t mod 7) / 7))

Demand swings over the week; what is not in stock is lost. The cost of a day is holding the stock
plus the demand not served. The author's PID tracks a stock level that rises on Fridays (a
setpoint that varies in time); the optimum orders just what each day needs. It uses what the
other test plants do not: ``step`` instead of ``derivatives``, a ``setpoint`` method and a
``start`` of its own.
"""

from __future__ import annotations

import math

import torch

from rl4eng.plants import Param, PhysicsPlant, register_plant


@register_plant
class Warehouse(PhysicsPlant):
    """Stock of one product, counted once a day: stock+ = stock + order - demand(day)."""

    name = "warehouse"
    states = {"stock": (0.0, 300.0)}
    actions = {"order": (0.0, 60.0)}
    units = {"stock": "pcs", "order": "pcs/day"}
    measured = "stock"
    starts = {"stock": (20.0, 120.0)}
    dt = 86400.0
    horizon = 28
    pid_gains = (0.5, 0.5 / (4 * 86400.0), 0.0)  # pcs/day per pc, integral time 4 days
    dp_points = 601
    mpc_points = 301
    time_varying = True  # the demand reads the day p.t

    demand = Param(25.0, "mean daily demand (pcs/day)", gt=0.0)
    swing = Param(0.6, "weekly swing of the demand, a share of the mean", low=0.0, lt=1.0)
    holding = Param(0.02, "cost of holding one piece for a day", low=0.0)
    shortage = Param(1.0, "cost of one piece of demand not served", low=0.0)
    base_stock = Param(60.0, "wanted stock on weekdays (pcs)")
    weekend_stock = Param(110.0, "wanted stock on Fridays, before the busy weekend (pcs)")

    def daily_demand(self, p):
        return p.demand * (1.0 + p.swing * torch.sin(2 * math.pi * (p.t % 7) / 7.0))

    def setpoint(self, t, p):
        return torch.where(t % 7 == 4, p.weekend_stock, p.base_stock)

    def start(self, shape, generator, p):
        # a triangle over the start range: the mean of two uniform draws
        low, high = self.starts["stock"]
        u = torch.rand(shape, generator=generator, device=generator.device)
        v = torch.rand(shape, generator=generator, device=generator.device)
        return {"stock": low + (high - low) * 0.5 * (u + v)}

    def step(self, state, action, p):
        return {"stock": state["stock"] + action["order"] - self.daily_demand(p)}

    def reward(self, state, action, next_state, p):
        unmet = (self.daily_demand(p) - state["stock"] - action["order"]).clamp(min=0.0)
        return -p.holding * next_state["stock"] - p.shortage * unmet
