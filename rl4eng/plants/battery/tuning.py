"""Tuning the battery's threshold rule on *training* days: an exact, batched grid search.

Only the order of a threshold among the day's prices matters, so the candidates are the midpoints
between consecutive distinct prices plus one value below the minimum and one above the maximum;
every pair ``low <= high`` is simulated (``low > high`` gives no new policy) with the env's own
physics (:meth:`BatteryEnv.dynamics`) and the policy's own law (:func:`rule_action`), on initial
charges drawn with a training seed (``tune_seed``), never on the evaluation seeds.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch

from rl4eng.plants.battery.baselines import CHAPTER_THRESHOLDS, RulePolicy, rule_action
from rl4eng.plants.battery.env import BatteryEnv
from rl4eng.plants.env import training_starts

__all__ = ["RuleTuning", "rule_returns", "threshold_candidates", "tune_rule", "tuned_rule"]


# ---------------------------------------------------------------------------------------- rule
def rule_returns(
    env: BatteryEnv, starts: torch.Tensor, low: torch.Tensor, high: torch.Tensor
) -> torch.Tensor:
    """Daily returns (minus the cost, $) of threshold pairs from given initial charges.

    Args:
        env: the battery env (its prices, physics and horizon are used).
        starts: initial charges (kWh), shape ``(S,)``.
        low: charge thresholds ($/kWh), shape ``(P,)``.
        high: discharge thresholds ($/kWh), shape ``(P,)``.

    Returns:
        Returns, shape ``(P, S)`` (float64).
    """
    n_pair, n_start = low.shape[0], starts.shape[0]
    charge = starts.reshape(1, n_start).expand(n_pair, n_start).clone()
    low, high = low.reshape(n_pair, 1), high.reshape(n_pair, 1)
    total = torch.zeros(n_pair, n_start, dtype=torch.float64, device=charge.device)
    for t in range(env.hours):
        price = env.prices[t]
        action = rule_action(price.reshape(1, 1), low, high).expand(n_pair, n_start)
        charge, grid = env.dynamics(charge, action)
        total -= price * grid
    return total


def threshold_candidates(prices: torch.Tensor, margin: float = 0.01) -> torch.Tensor:
    """The thresholds that give distinct rules: one below the lowest price, the midpoints between
    consecutive distinct prices, one above the highest price (``margin`` $/kWh outside)."""
    distinct = torch.unique(prices.to(torch.float64))
    return torch.cat(
        [distinct[:1] - margin, (distinct[1:] + distinct[:-1]) / 2, distinct[-1:] + margin]
    )


@dataclass(frozen=True)
class RuleTuning:
    """Result of :func:`tune_rule`.

    Attributes:
        low, high: the best thresholds ($/kWh).
        train_return: their mean daily return (minus the cost, $) on the training starts.
        chapter_train_return: the chapter's thresholds there.
        n_pairs: number of threshold pairs simulated.
        n_starts: number of training starts.
        seed: the ``tune_seed`` of the training starts.
        seconds: wall time of the search (s).
        cpu_seconds: CPU time of this process during the search (s; steadier than the wall
            time on a shared machine).
    """

    low: float
    high: float
    train_return: float
    chapter_train_return: float
    n_pairs: int
    n_starts: int
    seed: int
    seconds: float
    cpu_seconds: float


def tune_rule(env: BatteryEnv, *, seed: int = 12345, n_starts: int = 64) -> RuleTuning:
    """Exact grid search of the battery rule's thresholds on training days.

    Ties (pairs with the same mean return, e.g. ones that differ only where nothing changes) go
    to the first pair in the order (low ascending, then high ascending).

    Args:
        env: the battery env.
        seed: seed of the training initial charges.
        n_starts: number of training days (initial charges).

    Returns:
        The best thresholds and how they were found.
    """
    began, began_cpu = time.perf_counter(), time.process_time()
    starts = training_starts(env, n_starts, seed, key="charge")
    cand = threshold_candidates(env.prices)
    i, j = torch.triu_indices(len(cand), len(cand))
    low = torch.cat([torch.tensor([CHAPTER_THRESHOLDS[0]], dtype=torch.float64), cand[i]])
    high = torch.cat([torch.tensor([CHAPTER_THRESHOLDS[1]], dtype=torch.float64), cand[j]])
    # Compare in the env's dtype, as the policy will.
    dtype = env.prices.dtype
    means = rule_returns(env, starts, low.to(dtype), high.to(dtype)).mean(-1).cpu()
    best = 1 + int(means[1:].argmax())
    return RuleTuning(
        low=float(low[best]),
        high=float(high[best]),
        train_return=float(means[best]),
        chapter_train_return=float(means[0]),
        n_pairs=len(low) - 1,
        n_starts=n_starts,
        seed=int(seed),
        seconds=time.perf_counter() - began,
        cpu_seconds=time.process_time() - began_cpu,
    )


def tuned_rule(
    env: BatteryEnv,
    *,
    tune_seed: int = 12345,
    tuned_on: BatteryEnv | None = None,
    **search,
) -> RulePolicy:
    """The threshold rule with thresholds from :func:`tune_rule`.

    Args:
        env: the battery env the rule runs on.
        tune_seed: seed of the training initial charges.
        tuned_on: tune on this battery instead of ``env``: the training plant, for a rule frozen
            as it was tuned while ``env`` changed.
        **search: further keyword arguments of :func:`tune_rule`.

    Returns:
        A :class:`RulePolicy` whose ``low``, ``high`` are the tuned thresholds (floats) and whose
        ``tuning`` attribute holds the :class:`RuleTuning` record.
    """
    result = tune_rule(env if tuned_on is None else tuned_on, seed=tune_seed, **search)
    policy = RulePolicy(result.low, result.high)
    policy.tuning = result
    return policy
