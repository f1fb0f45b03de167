"""Everything the market baselines learn, learnt on the *train* split only.

Whatever split a plant is judged on, its baselines are tuned on a train-split copy of it
(:meth:`BatteryMarketEnv.split_copy`), from training episodes drawn with ``tune_seed``: the test
split (and the validation split) are never used to choose anything.

* :func:`tune_rule`: the threshold rule's two thresholds, an exact grid search over pairs of 41
  quantiles of the train prices (0%, 2.5%, ..., 100%) with ``low <= high``.
* :func:`tune_ranking`: the ranking rule's ``k`` cheapest and ``m`` dearest hours, 0..12 each.
* :func:`fit_ridge_forecaster`: the ridge forecast of the next 23 hours on every hour of the
  train split; the penalty is chosen on the last third of the train split's hours (in time
  order), then the model is refitted on all of them.

The searches simulate every candidate at once with the env's own physics (``env.dynamics``) and
the policies' own laws (:func:`rule_action`, :func:`ranking_action`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import torch

from rl4eng.plants.battery.baselines import CHAPTER_THRESHOLDS, RulePolicy, rule_action
from rl4eng.plants.battery_market.baselines import RankingRule, ranking_action
from rl4eng.plants.battery_market.env import DAY_AHEAD_HOURS, BatteryMarketEnv
from rl4eng.plants.battery_market.forecast import RidgeForecaster

__all__ = [
    "Tuning",
    "fit_ridge_forecaster",
    "simulate_returns",
    "training_episodes",
    "tune_ranking",
    "tune_rule",
    "tuned_ranking",
    "tuned_rule",
]


@dataclass(frozen=True)
class Tuning:
    """Result of a search on training episodes.

    Attributes:
        params: the best parameters.
        train_return: their mean episode return ($, minus the cost) on the training episodes.
        n_candidates: candidates simulated.
        n_episodes: training episodes.
        seed: the ``tune_seed`` they were drawn with.
        seconds: wall time of the search (s).
    """

    params: dict[str, float]
    train_return: float
    n_candidates: int
    n_episodes: int
    seed: int
    seconds: float


def training_episodes(
    env: BatteryMarketEnv, *, seed: int, n: int
) -> tuple[BatteryMarketEnv, torch.Tensor, torch.Tensor]:
    """``n`` training episodes of ``env``'s plant: the train-split copy, start indices, charges."""
    train = env.split_copy("train", batch_size=n, seed=seed)
    train.reset()
    return train, train.start.clone(), train.charge.clone()


def simulate_returns(
    env: BatteryMarketEnv,
    start: torch.Tensor,
    charge: torch.Tensor,
    n_candidates: int,
    action_of: Callable[[int, torch.Tensor], torch.Tensor],
) -> torch.Tensor:
    """Episode returns ($) of ``n_candidates`` policies from the same episodes.

    Args:
        env: the plant (its prices, physics, wear cost and episode length).
        start: ``(S,)`` series indices of the episodes' first hours.
        charge: ``(S,)`` initial charges (kWh).
        n_candidates: ``P``, the policies simulated side by side.
        action_of: ``(hour of the episode, charge (P, S)) -> actions (P, S)``.

    Returns:
        ``(P, S)`` float64 returns.
    """
    charge = charge.reshape(1, -1).expand(n_candidates, -1).clone()
    total = torch.zeros(charge.shape, dtype=torch.float64, device=charge.device)
    for t in range(env.hours):
        price = env.series_prices[start + t]
        action = action_of(t, charge)
        after, grid = env.dynamics(charge, action)
        total -= (price * grid).to(torch.float64)
        if env.wear_cost:
            total -= env.wear_cost * (after - charge).abs().to(torch.float64)
        charge = after
    return total


def _best(returns: torch.Tensor) -> tuple[int, float]:
    means = returns.mean(-1)
    best = int(means.argmax())  # ties: the first candidate
    return best, float(means[best])


def tune_rule(env: BatteryMarketEnv, *, seed: int, n_episodes: int = 128) -> Tuning:
    """Both thresholds of the rule, searched on training episodes (see the module docstring)."""
    began = time.perf_counter()
    train, start, charge = training_episodes(env, seed=seed, n=n_episodes)
    first, last = train.split_window("train")
    levels = torch.linspace(0.0, 1.0, 41, dtype=torch.float64, device=train.device)
    quantiles = torch.quantile(train.series_prices64[first : last + 1], levels)
    i, j = torch.triu_indices(len(quantiles), len(quantiles), device=train.device)
    dtype = train.series_prices.dtype
    low = torch.cat([torch.tensor([CHAPTER_THRESHOLDS[0]], dtype=torch.float64), quantiles[i]])
    high = torch.cat([torch.tensor([CHAPTER_THRESHOLDS[1]], dtype=torch.float64), quantiles[j]])
    low_t, high_t = low.to(dtype).unsqueeze(-1), high.to(dtype).unsqueeze(-1)

    def action_of(t: int, _charge: torch.Tensor) -> torch.Tensor:
        price = train.series_prices[start + t].unsqueeze(0)
        return rule_action(price, low_t, high_t)

    returns = simulate_returns(train, start, charge, len(low), action_of)
    best, value = _best(returns[1:])
    return Tuning(
        params={"low": float(low[best + 1]), "high": float(high[best + 1])},
        train_return=value,
        n_candidates=len(low) - 1,
        n_episodes=n_episodes,
        seed=int(seed),
        seconds=time.perf_counter() - began,
    )


def tuned_rule(
    env: BatteryMarketEnv, *, tune_seed: int, tuned_on: BatteryMarketEnv | None = None
) -> RulePolicy:
    """The threshold rule tuned on the train split of ``tuned_on`` (default: ``env``'s plant)."""
    result = tune_rule(env if tuned_on is None else tuned_on, seed=tune_seed)
    policy = RulePolicy(result.params["low"], result.params["high"])
    policy.tuning = result
    return policy


def tune_ranking(
    env: BatteryMarketEnv, *, seed: int, n_episodes: int = 128, most: int = 12
) -> Tuning:
    """The ranking rule's ``k`` cheapest and ``m`` dearest hours (0..``most``), on training episodes."""
    began = time.perf_counter()
    train, start, charge = training_episodes(env, seed=seed, n=n_episodes)
    k, m = torch.meshgrid(torch.arange(most + 1), torch.arange(most + 1), indexing="ij")
    cheapest, dearest = k.reshape(-1, 1), m.reshape(-1, 1)
    offsets = torch.arange(1, DAY_AHEAD_HOURS + 1, device=train.device)

    def action_of(t: int, _charge: torch.Tensor) -> torch.Tensor:
        index = start + t
        price = train.series_prices[index].unsqueeze(-1)
        ahead = train.series_prices[index.unsqueeze(-1) + offsets]
        return ranking_action(price.unsqueeze(0), ahead.unsqueeze(0), cheapest, dearest)

    returns = simulate_returns(train, start, charge, cheapest.shape[0], action_of)
    best, value = _best(returns)
    return Tuning(
        params={"cheapest": int(cheapest[best]), "dearest": int(dearest[best])},
        train_return=value,
        n_candidates=cheapest.shape[0],
        n_episodes=n_episodes,
        seed=int(seed),
        seconds=time.perf_counter() - began,
    )


def tuned_ranking(
    env: BatteryMarketEnv, *, tune_seed: int, tuned_on: BatteryMarketEnv | None = None
) -> RankingRule:
    """The ranking rule tuned on the train split of ``tuned_on`` (default: ``env``'s plant)."""
    result = tune_ranking(env if tuned_on is None else tuned_on, seed=tune_seed)
    policy = RankingRule(result.params["cheapest"], result.params["dearest"])
    policy.tuning = result
    return policy


def fit_ridge_forecaster(env: BatteryMarketEnv) -> RidgeForecaster:
    """The ridge forecast of the next 23 hours, fitted on every hour of ``env``'s train split.

    The features are what the agent observes at that hour (the observation's price and calendar
    part), so the forecaster sees exactly what the agent sees; one fit per market and
    observation layout (:meth:`BatteryMarketEnv.train_forecaster`).
    """
    if env.day_ahead:
        raise ValueError("the ridge forecaster is for price_info=past (day_ahead knows 24 h)")
    return env.train_forecaster()
