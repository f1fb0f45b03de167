"""The market battery's figure: one week of real prices, and what the agent, MPC and the optimum did."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib.pyplot as plt
import numpy as np
import torch

from rl4eng.plants.battery.figures import draw_action_cells, finish_charge_axes
from rl4eng.plots import (
    check_episode,
    policy_style,
    save_figure,
    state_series,
    steps_alive,
    to_numpy,
)

if TYPE_CHECKING:
    from tensordict import TensorDictBase


def plot_market_week(
    env: Any,
    trajectories: Mapping[str, TensorDictBase],
    alive: Mapping[str, torch.Tensor],
    path: str | Path,
    *,
    names: Sequence[str] | None = None,
    episode: int = 0,
) -> Path:
    """Prices, state of charge and actions over one episode (a week) of the market battery.

    Top: the hourly price ($/MWh) as a step line, 0 dotted. Middle: the state of charge (kWh) of
    each policy in ``names`` (the start included), the capacity dotted; the legend gives each
    policy's cost ($ per week). Bottom: one row of cells per policy, its action in each hour
    (green charge, grey hold, red discharge). Vertical lines mark local midnights.

    Args:
        env: the :class:`~rl4eng.plants.battery_market.env.BatteryMarketEnv` they ran on.
        trajectories: policy name -> TensorDict of batch shape ``(episodes, T)``.
        alive: policy name -> bool ``(episodes, T)`` mask of the steps of the first episode.
        path: PNG file to write.
        names: the policies to draw, in order (default: all).
        episode: which episode (the same week and start for every policy).

    Returns:
        The path written.
    """
    check_episode(trajectories, episode)
    names = [n for n in (names or list(trajectories)) if n in trajectories]
    hours = int(env.hours)
    first = trajectories[names[0]][episode]
    prices = to_numpy(first["price"][:, 0]) * 1000.0
    hour_of_day = to_numpy(first["hour_of_day"][:, 0])
    midnights = np.flatnonzero(hour_of_day == 0)
    start_index = int(first["episode_start"][0, 0])
    week_start = env.series.local_dates[start_index]
    fig, (ax_price, ax_soc, ax_act) = plt.subplots(
        3,
        1,
        figsize=(12.0, 6.6 + 0.22 * len(names)),
        sharex=True,
        gridspec_kw={"height_ratios": [1.5, 2.5, 0.22 * len(names) + 0.3]},
    )
    ax_price.step(
        np.arange(hours + 1), np.append(prices, prices[-1]), where="post", color="tab:olive"
    )
    ax_price.axhline(0.0, color="black", linewidth=0.6, linestyle=":")
    ax_price.set_ylabel("price ($/MWh)")
    ax_price.grid(True, axis="y", alpha=0.3)

    actions = _charge_lines(ax_soc, env, trajectories, alive, names, episode, hours)
    finish_charge_axes(ax_soc, float(env.capacity), cost_title="cost ($ per week)")
    draw_action_cells(ax_act, actions, names)
    for ax in (ax_price, ax_soc, ax_act):
        for m in midnights:
            ax.axvline(m, color="black", linewidth=0.5, alpha=0.35)
    ax_act.set_xlabel(f"hour of the episode (h; lines at local midnight, from {week_start})")
    ax_act.set_xticks(range(0, hours + 1, 24))
    charge0 = float(first["charge"][0, 0])
    ax_price.set_title(
        f"{env.market}, {env.split} split, week from {week_start} (episode {episode}); start "
        f"charge {charge0:.2f} kWh"
    )
    fig.tight_layout()
    return save_figure(fig, path)


def _charge_lines(ax_soc, env, trajectories, alive, names, episode: int, hours: int) -> np.ndarray:
    """Each policy's state of charge on ``ax_soc`` (its week's cost in the legend); their actions,
    one row per policy (NaN past a policy's episode)."""
    actions = np.full((len(names), hours), np.nan)
    for row, name in enumerate(names):
        traj = trajectories[name]
        n = min(steps_alive(alive, name, episode, traj.batch_size[1]), hours)
        if n == 0:
            continue
        ep = traj[episode, :n]
        charge = state_series(ep, "charge")
        # The week's cost from the physics (the reward may count savings instead).
        whole = torch.ones((1, n), dtype=torch.bool)
        cost = float(env.episode_metrics(ep.unsqueeze(0), whole)["weekly_cost"][0])
        ax_soc.plot(
            np.arange(n + 1),
            charge,
            linewidth=1.5,
            label=f"{name}: ${cost:.2f}",
            **policy_style(name),
        )
        actions[row, :n] = to_numpy(ep["action"].reshape(n))
    return actions
