"""Battery energy arbitrage: charge when electricity is cheap, discharge when it is dear.

The chapter's plant (section "Example 3: Battery Energy Management"), one step per hour for 24
hours: a 10 kWh battery, 2 kWh per hour charge rate, efficiency 0.9, and a house that draws a base
load of 1 kWh every hour. Prices follow the chapter's profile::

    price(h) = 0.05 + 0.10 * exp(-(h - 16)^2 / 20) + 0.03 * sin(h * pi / 12)     $/kWh

Actions, with the chapter's energy accounting (kept exactly, including its quirks):

* 0 charge: buy ``charge_rate`` kWh on top of the base load; the battery gains
  ``efficiency * charge_rate`` (clipped at the capacity: energy bought above it is lost).
* 1 hold: buy the base load.
* 2 discharge: take ``min(charge, charge_rate)`` kWh out of the battery; it offsets
  ``efficiency`` times that of the base load (never below zero grid energy: any surplus is lost).

The reward is ``-price * grid_energy`` ($). The end of the day is *terminal* (the objective is
the daily cost), not a truncation. The initial charge is uniform in ``[0.2, 0.8]`` times
the capacity. The tabular state is ``hour * n_charge_bins + int(charge / capacity * (n - 1))``,
the chapter's binning (11 bins = 0%, 10%, ..., 100%); an extra row of states holds hour 24, the
terminal hour.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torchrl.data import Bounded, Categorical, Composite, Unbounded

from rl4eng.plants.env import EngineeringEnv, check_range
from rl4eng.plants.params import Param

__all__ = [
    "CHARGE",
    "DISCHARGE",
    "HOLD",
    "BatteryEnv",
    "BatteryPhysics",
    "battery_dynamics",
    "chapter_prices",
]

CHARGE, HOLD, DISCHARGE = 0, 1, 2


def chapter_prices(hours: int = 24) -> list[float]:
    """The chapter's daily price profile in $/kWh, one price per hour."""
    return [
        0.05 + 0.10 * math.exp(-((h - 16) ** 2) / 20) + 0.03 * math.sin(h * math.pi / 12)
        for h in range(hours)
    ]


def battery_dynamics(
    charge: torch.Tensor,
    action: torch.Tensor,
    *,
    capacity: float,
    charge_rate: float,
    efficiency: float,
    base_load: float,
    export: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One hour of the battery: ``(charge after, grid energy bought)`` in kWh.

    ``action`` holds 0 (charge), 1 (hold) or 2 (discharge). The only copy of the physics: the env,
    the rule tuner and the dynamic programme all call it. With ``export`` a discharge that
    delivers more than the base load sells the surplus to the grid (the grid energy goes
    negative); without it (the chapter) the surplus is lost and the grid energy is never below 0.
    """
    charging = action == CHARGE
    discharging = action == DISCHARGE
    released = torch.minimum(charge, torch.full_like(charge, charge_rate))
    charge_after = torch.where(
        charging,
        (charge + charge_rate * efficiency).clamp(max=capacity),
        torch.where(discharging, charge - released, charge),
    )
    # The constant branches as Python scalars: torch.where broadcasts them in the kernel (same
    # dtype, same numbers as full_like tensors) without allocating and filling two per step.
    delivered = base_load - released * efficiency
    grid = torch.where(
        charging,
        base_load + charge_rate,
        torch.where(discharging, delivered if export else delivered.clamp(min=0.0), base_load),
    )
    return charge_after, grid


class BatteryPhysics:
    """The chapter battery's physics for an env: one copy for :class:`BatteryEnv` and the market.

    The env sets ``capacity``, ``charge_rate``, ``efficiency``, ``base_load`` (kWh, kWh per hour)
    and ``n_charge_bins``; ``export`` (sell a discharge's surplus) is off unless it sets it.
    """

    export: bool = False

    def dynamics(self, charge: torch.Tensor, action: torch.Tensor):
        """:func:`battery_dynamics` with this env's parameters: ``(charge after, grid kWh)``."""
        return battery_dynamics(
            charge,
            action,
            capacity=self.capacity,
            charge_rate=self.charge_rate,
            efficiency=self.efficiency,
            base_load=self.base_load,
            export=self.export,
        )

    def charge_bin(self, charge: torch.Tensor) -> torch.Tensor:
        """The chapter's bin of a charge: ``int(charge / capacity * (n - 1))``, clipped."""
        frac = charge / self.capacity
        return (frac * (self.n_charge_bins - 1)).long().clamp(0, self.n_charge_bins - 1)


class BatteryEnv(BatteryPhysics, EngineeringEnv):
    """Batched battery arbitrage over one day (see the module docstring for the accounting).

    Keys: ``observation`` = [hour / hours, sin, cos of the hour angle, state of charge, price now,
    price next hour]; ``state`` = hour x charge bin; ``charge`` (kWh); ``hour``; ``price``;
    ``step_count``.

    The keyword arguments, with their units and allowed ranges, are :attr:`parameters` (the
    ``Args:`` below is made from it); the defaults are the signature's.
    """

    name = "battery"
    plant_state_keys = ("charge",)
    parameters = {
        "capacity": Param(doc="battery capacity in kWh", gt=0.0),
        "charge_rate": Param(doc="energy moved per hour in kWh", gt=0.0),
        "efficiency": Param(doc="charge and discharge efficiency", gt=0.0, high=1.0),
        "base_load": Param(doc="house demand per hour in kWh", low=0.0),
        "hours": Param(doc="steps per episode", gt=0),
        "prices": Param(
            doc="one price per hour in $/kWh (``hours`` finite values); ``None`` = the chapter's "
            "profile",
        ),
        "init_soc_low": Param(
            doc="lower end of the uniform initial state of charge (fraction of capacity)",
            low=0.0,
            high=1.0,
        ),
        "init_soc_high": Param(
            doc="upper end of the uniform initial state of charge, at least ``init_soc_low``",
            low=0.0,
            high=1.0,
        ),
        "n_charge_bins": Param(doc="tabular charge bins", low=2),
    }

    def __init__(
        self,
        *,
        capacity: float = 10.0,
        charge_rate: float = 2.0,
        efficiency: float = 0.9,
        base_load: float = 1.0,
        hours: int = 24,
        prices: Sequence[float] | None = None,
        init_soc_low: float = 0.2,
        init_soc_high: float = 0.8,
        n_charge_bins: int = 11,
        **kwargs,
    ) -> None:
        params = {k: v for k, v in locals().items() if k not in ("self", "kwargs", "__class__")}
        self.check_parameters(params)
        # Rules between parameters (each one alone is checked by the table).
        check_range("init_soc_high", init_soc_high, init_soc_low, 1.0)
        if prices is None:
            prices = chapter_prices(int(hours))
        prices = [float(p) for p in prices]
        if len(prices) != int(hours):
            raise ValueError(
                f"prices has {len(prices)} values: give exactly hours={int(hours)} prices, one per hour"
            )
        if any(not math.isfinite(p) for p in prices):
            raise ValueError("prices contains a non-finite value: give finite prices in $/kWh")
        self.capacity = float(capacity)
        self.charge_rate = float(charge_rate)
        self.efficiency = float(efficiency)
        self.base_load = float(base_load)
        self.hours = int(hours)
        self.max_steps = self.hours
        self.prices_list = prices
        self.init_soc_low = float(init_soc_low)
        self.init_soc_high = float(init_soc_high)
        self.n_charge_bins = int(n_charge_bins)
        super().__init__(params=params, **kwargs)
        self.prices = torch.tensor(prices, device=self.device)
        self.charge = torch.zeros(self.batch_size, device=self.device)
        # The hour's part of the observation for hours 0..hours (the terminal hour included),
        # computed once: a step gathers its row (faster than six columns at 65536 plants).
        self._hour_rows = self.hour_features(torch.arange(self.hours + 1, device=self.device))

    stochastic = False

    def _make_specs(self) -> None:
        b = self.batch_size
        self.observation_spec = Composite(
            observation=Unbounded((*b, 6), device=self.device),
            state=Categorical((self.hours + 1) * self.n_charge_bins, shape=b, device=self.device),
            charge=Bounded(0.0, self.capacity, (*b, 1), device=self.device),
            hour=Unbounded((*b, 1), dtype=torch.int64, device=self.device),
            price=Unbounded((*b, 1), device=self.device),
            step_count=Unbounded((*b, 1), dtype=torch.int64, device=self.device),
            shape=b,
            device=self.device,
        )
        self.action_spec = Categorical(3, shape=b, device=self.device)
        self.reward_spec = Unbounded((*b, 1), device=self.device)

    def price_at(self, hour: torch.Tensor) -> torch.Tensor:
        """Price ($/kWh) at ``hour`` (the terminal hour reads the last price)."""
        # index_select, not ``prices[index]``: the same values, about 3x faster at 65536 plants.
        index = hour.clamp(max=self.hours - 1)
        return self.prices.index_select(0, index.reshape(-1)).reshape(index.shape)

    def _init_state(self, mask: torch.Tensor | None) -> None:
        fresh = self._uniform(self.init_soc_low, self.init_soc_high) * self.capacity
        self.charge = fresh if mask is None else torch.where(mask, fresh, self.charge)

    def _advance(self, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        action = self._check_discrete_action(action.reshape(self.batch_size), 3)
        price = self.price_at(self.step_count)
        self.charge, grid = self.dynamics(self.charge, action)
        reward = -price * grid
        # The day is the whole problem (a daily cost), so its end is terminal, not a time limit:
        # nothing is owed after hour 24, and value-based agents must not bootstrap past it.
        # (step + 1 >= hours, without the int64 addition)
        return reward, self.step_count >= self.hours - 1

    def hour_features(self, hour: torch.Tensor) -> torch.Tensor:
        """The observation without the charge at ``hour``: ``(..., 6)``, column 3 (the charge) 0.

        Columns: hour / hours, sin and cos of the hour's angle, 0, price now, next price.
        """
        angle = hour.to(self.charge.dtype) * (2 * math.pi / 24)
        columns = [
            hour.to(self.charge.dtype) / self.hours,
            torch.sin(angle),
            torch.cos(angle),
            torch.zeros_like(angle),
            self.price_at(hour),
            self.price_at(hour + 1),
        ]
        return torch.stack(columns, dim=-1)

    def _observe(self) -> dict[str, torch.Tensor]:
        hour = self.step_count
        if int(hour.max()) <= self.hours:
            observation = self._hour_rows.index_select(0, hour.reshape(-1)).reshape(*hour.shape, 6)
        else:  # stepped past the end of the day without a reset
            observation = self.hour_features(hour)
        observation[..., 3] = self.charge / self.capacity
        price = observation[..., 4].clone()
        return {
            "observation": observation,
            "state": hour * self.n_charge_bins + self.charge_bin(self.charge),
            "charge": self.charge.unsqueeze(-1).clone(),
            "hour": hour.unsqueeze(-1).clone(),
            "price": price.unsqueeze(-1),
            "step_count": hour.unsqueeze(-1).clone(),
        }

    def episode_metrics(self, trajectory, alive):
        """Battery metrics per day: cost ($), energy bought (kWh), throughput, cycles.

        Energy throughput is the total charge moved in and out of the battery (kWh); equivalent
        full cycles divide it by twice the capacity.
        """
        reward = trajectory["next", "reward"][..., 0] * alive
        cost = -reward.sum(-1)
        charge = torch.cat(
            [trajectory["charge"][..., :1, 0], trajectory["next", "charge"][..., 0]], dim=-1
        )
        moved = (charge[..., 1:] - charge[..., :-1]).abs() * alive
        throughput = moved.sum(-1)
        return {
            "daily_cost": cost,
            "energy_throughput": throughput,
            "full_cycles": throughput / (2 * self.capacity),
            "final_charge": charge[..., -1],
        }
