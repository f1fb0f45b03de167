"""The battery: buy and store energy when it is cheap, use it when it is dear (the chapter's rules).

=================  ==========================================================================
``env.py``         the physics (``battery_dynamics``) and the batched env ``BatteryEnv``
``baselines.py``   ``hold`` and the price-threshold rule
``tuning.py``      the rule's thresholds, searched exactly on training days
``optimal.py``     the exact optimum by dynamic programming over the reachable charges
``figures.py``     prices, charge and actions of every policy over one day; the action map
=================  ==========================================================================
"""

from __future__ import annotations

import numpy as np

from rl4eng.plants.battery.baselines import CHAPTER_THRESHOLDS, HoldPolicy, RulePolicy
from rl4eng.plants.battery.env import BatteryEnv, battery_dynamics, chapter_prices
from rl4eng.plants.battery.figures import plot_battery_policy_view, plot_battery_trajectories
from rl4eng.plants.battery.optimal import BatteryOptimal
from rl4eng.plants.battery.tuning import tuned_rule
from rl4eng.plants.plant import Metric, Plant, QualityTarget
from rl4eng.plants.registry import register_plant
from rl4eng.random_policy import RandomPolicy

__all__ = [
    "BatteryEnv",
    "BatteryOptimal",
    "BatteryPlant",
    "HoldPolicy",
    "RulePolicy",
    "battery_dynamics",
    "chapter_prices",
    "savings_metrics",
    "tuned_rule",
]


def savings_metrics(summary, *, cost_key: str, reference: str = "hold") -> None:
    """Add ``savings_vs_hold`` and ``optimal_savings_share`` to every entry of a summary.

    Savings are the reference's mean cost (``cost_key``) minus the policy's; the share is the
    policy's savings over the optimum's (only when the optimum saves anything).
    """
    if reference not in summary:
        return
    hold_cost = summary[reference]["metrics"][cost_key]
    optimal = summary.get("optimal")
    best = hold_cost - optimal["metrics"][cost_key] if optimal else None
    for entry in summary.values():
        savings = hold_cost - entry["metrics"][cost_key]
        entry["metrics"]["savings_vs_hold"] = savings
        if best is not None and best > 1e-12:
            entry["metrics"]["optimal_savings_share"] = savings / best


@register_plant
class BatteryPlant(Plant):
    """The battery's declaration: hold and rule baselines, the exact optimum, cost metrics."""

    name = "battery"
    env_cls = BatteryEnv
    title = "battery"
    reference = "hold"
    reference_text = "`hold`"
    metrics = (
        Metric("daily_cost", "daily cost ($)", "{:.4f}", report=True),
        Metric("savings_vs_hold", "savings vs hold ($)", "{:.4f}"),
        Metric("optimal_savings_share", "share of optimal savings", "{:.1%}", report=True),
        Metric("energy_throughput", "throughput (kWh)", "{:.1f}"),
    )
    tuned_baselines = ("rule_tuned",)
    gym_id = "rl4eng/Battery-v0"
    # The reference is hold, so a score is the share of the optimal savings.
    quality_targets = (
        QualityTarget("dqn", "optimal_savings_share", 0.99),
        QualityTarget("ppo", "optimal_savings_share", 0.98),
        QualityTarget("qlearning", "optimal_savings_share", 0.98),
    )
    order = 1

    def baseline_factories(self, env, *, tune_seed, tuned_on=None):
        """``hold``, ``rule`` (the chapter's), ``rule_tuned`` and ``random`` (seed 0)."""
        return {
            "hold": HoldPolicy,
            "rule": lambda: RulePolicy(*CHAPTER_THRESHOLDS),
            "rule_tuned": lambda: tuned_rule(env, tune_seed=tune_seed, tuned_on=tuned_on),
            "random": lambda: RandomPolicy(env, seed=0),
        }

    def optimum(self, env):
        return BatteryOptimal(env)

    def derive_metrics(self, summary):
        savings_metrics(summary, cost_key="daily_cost")

    def plot_trajectories(self, env, trajectories, alive, out_dir, *, policies):
        return [plot_battery_trajectories(env, trajectories, alive, out_dir / "trajectories.png")]

    def plot_policy_view(self, env, policies, out_dir):
        """The action over hour and charge of each policy, beside the optimum's."""
        return [plot_battery_policy_view(env, policies, out_dir / "policy_view.png")]

    def observation_bounds(self, env):
        # Fractions of the day and of the capacity, a sine and a cosine, and two prices.
        p_lo, p_hi = min(env.prices_list), max(env.prices_list)
        low = np.array([0.0, -1.0, -1.0, 0.0, p_lo, p_lo], np.float32)
        high = np.array([1.0, 1.0, 1.0, 1.0, p_hi, p_hi], np.float32)
        return low, high
