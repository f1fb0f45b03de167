"""The battery on real day-ahead prices: trained on past years, judged on an unseen one.

=================  ==========================================================================
``prices.py``      the shipped markets (DE-LU, ES, US-CAL-CISO, 2020-2024) and a user's own CSV
``env.py``         ``BatteryMarketEnv``: the chapter's battery (``battery_dynamics``), a week
                   of real prices per episode, splits by date, what the policy may see
``optimal.py``     the exact DP on each plant's charge lattice; perfect foresight
``baselines.py``   the ranking rule; MPC on the naive, the published and the ridge forecast
``forecast.py``    the ridge forecast of the next 23 h (``mpc_forecast``, ``forecast_features``)
``tuning.py``      thresholds, rankings and the ridge forecaster, fitted on the train split
``figures.py``     one week: prices, the charge and the actions of the agent, MPC, optimum
=================  ==========================================================================

Agents train on ``env.split`` (``train``, 2020-2022, by default), their periodic evaluations run
on the ``validation`` split (2023, where settings are chosen) and the final table on the
``test`` split (2024), which nothing is tuned on (:meth:`BatteryMarketPlant.eval_params`).
"""

from __future__ import annotations

import numpy as np

from rl4eng.plants.battery import HoldPolicy, RulePolicy, savings_metrics
from rl4eng.plants.battery.baselines import CHAPTER_THRESHOLDS
from rl4eng.plants.battery_market import models  # noqa: F401  (registers its networks)
from rl4eng.plants.battery_market.baselines import (
    MPCPolicy,
    RankingRule,
    naive_forecast,
    published_forecast,
)
from rl4eng.plants.battery_market.env import (
    MIN_SPREAD,
    PRICE_SCALE,
    RELATIVE_CLIP,
    WINDOW_STATS,
    BatteryMarketEnv,
)
from rl4eng.plants.battery_market.figures import plot_market_week
from rl4eng.plants.battery_market.forecast import FORECAST_HOURS, RidgeForecaster
from rl4eng.plants.battery_market.optimal import ChargeLattice, MarketOptimal, backward_induction
from rl4eng.plants.battery_market.prices import (
    REGIONS,
    PriceSeries,
    load_prices_csv,
    load_region,
)
from rl4eng.plants.battery_market.tuning import fit_ridge_forecaster, tuned_ranking, tuned_rule
from rl4eng.plants.plant import Metric, Plant, QualityTarget
from rl4eng.plants.registry import register_plant
from rl4eng.random_policy import RandomPolicy

__all__ = [
    "REGIONS",
    "BatteryMarketEnv",
    "BatteryMarketPlant",
    "ChargeLattice",
    "MPCPolicy",
    "MarketOptimal",
    "PriceSeries",
    "RankingRule",
    "RidgeForecaster",
    "backward_induction",
    "fit_ridge_forecaster",
    "load_prices_csv",
    "load_region",
]

#: the baselines drawn in the figure beside the agents and the optimum.
FIGURE_BASELINES = ("mpc", "mpc_forecast")


@register_plant
class BatteryMarketPlant(Plant):
    """The declaration: rules, ranking, MPC baselines, perfect foresight, weekly cost metrics."""

    name = "battery_market"
    env_cls = BatteryMarketEnv
    title = "battery on day-ahead prices"
    reference = "hold"
    reference_text = "`hold`"
    metrics = (
        Metric("weekly_cost", "weekly cost ($)", "{:.2f}", report=True),
        Metric("savings_vs_hold", "saved vs hold ($/week)", "{:.2f}", report=True),
        Metric(
            "optimal_savings_share", "share of perfect-foresight savings", "{:.1%}", report=True
        ),
        Metric("energy_throughput", "throughput (kWh/week)", "{:.0f}"),
        Metric("forecast_mae", "forecast MAE ($/MWh)", "{:.1f}", report=True),
    )
    tuned_baselines = ("rule_tuned", "ranking", "mpc_forecast")
    gym_id = "rl4eng/BatteryMarket-v0"
    # The reference is hold, so a score is the share of the perfect-foresight savings. The
    # issue's targets: for the best of dqn and ppo in past mode (dqn is the better of the two),
    # and in day_ahead mode for DQN planning over the published prices (its preset); the paired
    # ones (P(> mpc_forecast) > 0.5, above the 24 h mpc) are on docs/results/markets.md.
    quality_targets = (
        QualityTarget("dqn", "optimal_savings_share", 0.80),
        QualityTarget(
            "dqn",
            "optimal_savings_share",
            0.97,
            overrides=("env.price_info=day_ahead", "env_algo=battery_market_dqn_plan"),
        ),
    )
    #: week-long episodes, a forecaster and two MPCs: issue 15's 60 s for one default command.
    command_budget_s = 60.0
    report_note = (
        "- **battery_market**: agents train on the train split (2020-2022), choose nothing on "
        "the test split, and are judged on it (2024); every baseline is tuned, and the ridge "
        "forecast fitted, on the train split. `optimal` has perfect foresight of the week's "
        "prices: with `price_info=past` no policy can reach it."
    )
    order = 3
    #: a user's price file is pinned by its content hash (BatteryMarketEnv's prices_sha256).
    data_params = ("prices_sha256",)

    # ------------------------------------------------------------------ baselines and optimum
    def baseline_factories(self, env, *, tune_seed, tuned_on=None):
        """``hold``, ``rule``, ``rule_tuned``, ``ranking`` (day_ahead), ``mpc``, ``mpc_forecast``
        (past) and ``random``; everything tuned on the train split of ``tuned_on`` or ``env``."""
        source = env if tuned_on is None else tuned_on
        policies = {
            "hold": HoldPolicy,
            "rule": lambda: RulePolicy(*CHAPTER_THRESHOLDS),
            "rule_tuned": lambda: tuned_rule(env, tune_seed=tune_seed, tuned_on=source),
        }
        horizon = env.mpc_horizon
        if env.day_ahead:
            policies["ranking"] = lambda: tuned_ranking(env, tune_seed=tune_seed, tuned_on=source)
            policies["mpc"] = lambda: MPCPolicy(
                env,
                published_forecast,
                horizon=horizon,
                in_keys=["price", "price_history", "price_ahead"],
            )
        else:
            policies["mpc"] = lambda: MPCPolicy(
                env, naive_forecast, horizon=horizon, in_keys=["price", "price_history"]
            )
            if not source.day_ahead:
                policies["mpc_forecast"] = lambda: MPCPolicy(
                    env,
                    fit_ridge_forecaster(source),
                    horizon=horizon,
                    in_keys=["price", "price_history", "observation"],
                )
        policies["random"] = lambda: RandomPolicy(env, seed=0)
        return policies

    def optimum(self, env):
        """Perfect foresight: the exact DP over each episode's realised prices."""
        return MarketOptimal(env)

    def optimum_is_exact(self, env):
        return True

    def optimum_note(self, env):
        judged = f"**Judged on the {env.describe_split()}**"
        if env.split == "test":
            judged += ", which no setting was chosen on"
        reach = (
            "`optimal` knows every price of the week in advance (perfect foresight, an upper "
            "bound): with `price_info=past` no policy can reach it."
            if not env.day_ahead
            else "`optimal` knows every price of the week in advance (perfect foresight); the "
            "policies know the next 24 hours."
        )
        return f"{judged}. {reach} Baselines are tuned on the train split."

    def eval_params(self, params, stage):
        """Periodic evaluations on the validation split, the final table on the test split.

        An agent trained on ``reward=scaled`` is judged in dollars (``savings``: the same
        schedules are optimal).
        """
        judged = {**params, "split": "validation" if stage == "periodic" else "test"}
        if judged.get("reward") == "scaled":
            judged["reward"] = "savings"
        return judged

    # ------------------------------------------------------------------ metrics
    def derive_metrics(self, summary):
        savings_metrics(summary, cost_key="weekly_cost")

    # ------------------------------------------------------------------ what the user sees
    def plot_trajectories(self, env, trajectories, alive, out_dir, *, policies):
        known = set(self.baseline_names(env, frozen=True))
        agents = [n for n in trajectories if n not in known and n != "optimal"]
        names = [*agents, *[n for n in FIGURE_BASELINES if n in trajectories], "optimal"]
        return [
            plot_market_week(env, trajectories, alive, out_dir / "trajectories.png", names=names)
        ]

    def observation_bounds(self, env):
        prices = env.series.prices
        spread = float(prices.max() - prices.min())
        n_calendar = env.n_base_features - 2 - (1 + env.price_history)
        n_calendar -= 24 if env.day_ahead else 0
        relative = env.n_base_features - 2 - n_calendar
        calendar_low = -1.0 if env.calendar == "sincos" else 0.0
        # the optional features: the relative forecast, then per window rank in [0, 1] and
        # min, max, mean minus the price now (differences of two clipped relative prices)
        n_forecast = FORECAST_HOURS if env.forecast_features else 0
        n_windows = (env.n_extra_features - n_forecast) // WINDOW_STATS
        window_low = [0.0, *[-2 * RELATIVE_CLIP] * 3] * n_windows
        window_high = [1.0, *[2 * RELATIVE_CLIP] * 3] * n_windows
        low = np.concatenate(
            [
                np.full(relative, -RELATIVE_CLIP),
                [float(prices.min()) / PRICE_SCALE, MIN_SPREAD / PRICE_SCALE],
                np.full(n_calendar, calendar_low),
                [0.0, 0.0],
                np.full(n_forecast, -RELATIVE_CLIP),
                window_low,
            ]
        ).astype(np.float32)
        high = np.concatenate(
            [
                np.full(relative, RELATIVE_CLIP),
                [float(prices.max()) / PRICE_SCALE, max(spread, MIN_SPREAD) / PRICE_SCALE],
                np.full(n_calendar, 1.0),
                [1.0, 1.0],
                np.full(n_forecast, RELATIVE_CLIP),
                window_high,
            ]
        ).astype(np.float32)
        return low, high
