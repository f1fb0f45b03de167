"""What an engineer would run instead of RL: rules, a daily ranking, and MPC on a forecast.

* ``hold``, ``rule`` (the chapter's thresholds, 0.06 and 0.10 $/kWh) and ``rule_tuned`` (both
  thresholds tuned): the battery's own :class:`~rl4eng.plants.battery.baselines.RulePolicy`.
* :class:`RankingRule` (``day_ahead`` only): charge when the price now is among the ``k``
  cheapest of the known horizon (now and the published next 24 hours), discharge when it is
  among the ``m`` dearest, hold otherwise (``k``, ``m`` tuned).
* :class:`MPCPolicy`: at every hour, plan by exact DP (:func:`backward_induction` on the charge
  lattice) over the next ``horizon`` hours of a price *forecast*, apply the first action, plan
  again an hour later. It knows the episode's end (it plans no further). Its forecasts:

  - :func:`naive_forecast` (``past``): the price now is known; hour ``t + k`` is forecast as the
    same hour of the last day, ``t + k - 24``;
  - :func:`published_forecast` (``day_ahead``): the published prices of the next 24 hours
    (beyond them, the last known day repeated);
  - :class:`~rl4eng.plants.battery_market.forecast.RidgeForecaster` (``mpc_forecast``): a
    ridge regression of the next 23 hours on
    exactly what the agent observes (the price and calendar part of its observation), fitted on
    the train split (:func:`~rl4eng.plants.battery_market.tuning.fit_ridge_forecaster`).

  Each writes its forecast of the next 23 hours as ``price_forecast`` ($/kWh), from which the
  evaluation reports the forecast error (``forecast_mae``, $/MWh).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase

from rl4eng.plants.battery.env import CHARGE, DISCHARGE, HOLD
from rl4eng.plants.battery_market.forecast import FORECAST_HOURS, RidgeForecaster
from rl4eng.plants.battery_market.optimal import ChargeLattice, backward_induction
from rl4eng.policy import FixedPolicy

__all__ = [
    "FORECAST_HOURS",
    "MPCPolicy",
    "RankingRule",
    "RidgeForecaster",
    "extend_daily",
    "naive_forecast",
    "published_forecast",
    "ranking_action",
]


def extend_daily(known: torch.Tensor, n_known: int, horizon: int) -> torch.Tensor:
    """Prices of hours ``t .. t + horizon - 1`` from the known ones, repeating the last known day.

    Args:
        known: ``(P, H + 1 + n_known)``: the prices of hours ``t - H .. t + n_known`` ($/kWh),
            oldest first.
        n_known: hours after ``t`` that are known.
        horizon: hours to return.

    Returns:
        ``(P, horizon)``: hour ``t + k`` is known for ``k <= n_known``, else the price of hour
        ``t + k - 24 j`` with the smallest ``j`` that makes it known.
    """
    past = known.shape[-1] - 1 - n_known
    offsets = []
    for k in range(horizon):
        j = k
        while j > n_known:
            j -= 24
        offsets.append(past + j)
    index = torch.tensor(offsets, device=known.device)
    return known.index_select(-1, index)


def _known_prices(tensordict: TensorDictBase, *, ahead: bool) -> tuple[torch.Tensor, int]:
    history = tensordict.get("price_history")  # most recent first
    parts = [history.flip(-1), tensordict.get("price")]
    n_known = 0
    if ahead:
        parts.append(tensordict.get("price_ahead"))
        n_known = parts[-1].shape[-1]
    return torch.cat(parts, dim=-1), n_known


def naive_forecast(tensordict: TensorDictBase, horizon: int) -> torch.Tensor:
    """The price now, then each hour as the same hour yesterday: ``(*batch, horizon)`` $/kWh."""
    known, n_known = _known_prices(tensordict, ahead=False)
    return extend_daily(known.reshape(-1, known.shape[-1]), n_known, horizon).reshape(
        *known.shape[:-1], horizon
    )


def published_forecast(tensordict: TensorDictBase, horizon: int) -> torch.Tensor:
    """The price now and the published next 24 hours (then the last day repeated)."""
    known, n_known = _known_prices(tensordict, ahead=True)
    return extend_daily(known.reshape(-1, known.shape[-1]), n_known, horizon).reshape(
        *known.shape[:-1], horizon
    )


class MPCPolicy(FixedPolicy):
    """Re-plan every hour by exact DP over a price forecast; apply the first action.

    Reads ``charge``, ``step_count``, the prices the forecast needs (``price``,
    ``price_history``, ``price_ahead``, ``observation``); writes ``action`` and
    ``price_forecast`` (its forecast of the next 23 hours, $/kWh).

    Args:
        env: the market env (its physics, episode length and wear cost).
        forecast: ``(tensordict, horizon) -> (*batch, horizon)`` prices ($/kWh) of hours
            ``t .. t + horizon - 1``.
        horizon: hours planned over (the episode's end cuts it short).
        in_keys: the keys the forecast reads.
    """

    def __init__(
        self,
        env,
        forecast: Callable[[TensorDictBase, int], torch.Tensor],
        *,
        horizon: int,
        in_keys: list[str],
    ) -> None:
        super().__init__(in_keys=["charge", "step_count", *in_keys])
        self.out_keys = ["action", "price_forecast"]
        self.forecast = forecast
        self.horizon = int(horizon)
        self.hours = int(env.hours)
        self.wear_cost = float(env.wear_cost)
        self.capacity, self.charge_rate = float(env.capacity), float(env.charge_rate)
        self._dynamics = env.dynamics
        self._lattice: ChargeLattice | None = None
        self._built_at: torch.Tensor | None = None
        self._built_from: torch.Tensor | None = None

    def _states(self, charge: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
        lattice = self._lattice
        # A plant at hour 0 starts a new episode: the lattice is built again (unless it was built
        # from these very plants), so no new start is matched to an old episode's lattice.
        fresh = not bool((step == 0).any()) or (
            lattice is not None
            and torch.equal(step, self._built_at)
            and torch.equal(charge, self._built_from)
        )
        if fresh and lattice is not None and lattice.n_plants == charge.numel():
            index, found = lattice.match(charge, (step - self._built_at).clamp(min=0))
            if bool(found.all()):
                return index
        # The set reachable from where every plant is now (a superset of what it can still reach).
        self._lattice = ChargeLattice(
            charge, self._dynamics, capacity=self.capacity, charge_rate=self.charge_rate
        )
        self._built_at, self._built_from = step.clone(), charge.clone()
        index, _ = self._lattice.match(charge, 0)
        return index

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        charge = tensordict.get("charge").reshape(-1)
        step = tensordict.get("step_count").reshape(-1)
        forecast = self.forecast(tensordict, max(self.horizon, FORECAST_HOURS + 1))
        flat = forecast.reshape(step.numel(), -1)
        index = self._states(charge, step)
        live = (self.hours - step).clamp(min=0, max=self.horizon)
        _, first = backward_induction(
            self._lattice, flat[:, : self.horizon], wear_cost=self.wear_cost, live=live
        )
        rows = torch.arange(step.numel(), device=step.device)
        action = first[rows, index].to(torch.int64)
        action = torch.where(live > 0, action, torch.full_like(action, HOLD))
        tensordict.set("action", action.reshape(tensordict.batch_size))
        hours = flat[:, 1 : FORECAST_HOURS + 1].to(tensordict.get("price").dtype)
        tensordict.set("price_forecast", hours.reshape(*tensordict.batch_size, FORECAST_HOURS))
        return tensordict


def ranking_action(
    price: torch.Tensor,
    ahead: torch.Tensor,
    cheapest: torch.Tensor | int,
    dearest: torch.Tensor | int,
) -> torch.Tensor:
    """Charge in the ``cheapest`` hours of the known horizon, discharge in the ``dearest``.

    Args:
        price: ``(..., 1)`` price now.
        ahead: ``(..., 24)`` the published prices of the next hours.
        cheapest: how many hours of the 25 (now and the next 24) to charge in; an int or a
            tensor broadcastable to ``price[..., 0]``.
        dearest: how many of them to discharge in, the same way.

    Returns:
        int64 actions: charge if fewer than ``cheapest`` known prices are below the price now,
        else discharge if fewer than ``dearest`` are above it, else hold.
    """
    below = (ahead < price).sum(-1)
    above = (ahead > price).sum(-1)
    charge = torch.full_like(below, CHARGE)
    return torch.where(
        below < cheapest,
        charge,
        torch.where(
            above < dearest, torch.full_like(below, DISCHARGE), torch.full_like(below, HOLD)
        ),
    )


class RankingRule(FixedPolicy):
    """The daily ranking rule on the published prices (``day_ahead``; see :func:`ranking_action`).

    Args:
        cheapest: charge when the price now is among this many cheapest of the 25 known hours.
        dearest: discharge when it is among this many dearest.
    """

    def __init__(self, cheapest: int, dearest: int) -> None:
        super().__init__(["price", "price_ahead"])
        self.cheapest, self.dearest = int(cheapest), int(dearest)

    def act(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The rule's action for every plant, int64 ``(*batch,)``."""
        return ranking_action(
            tensordict.get("price"), tensordict.get("price_ahead"), self.cheapest, self.dearest
        )

    def extra_repr(self) -> str:
        return f"cheapest={self.cheapest}, dearest={self.dearest}"
