"""The battery's figure: prices, charge and actions of every policy over one day."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.colors import ListedColormap
from matplotlib.patches import Patch

from rl4eng.plots import check_episode, legend, policy_style, save_figure, steps_alive, to_numpy

if TYPE_CHECKING:
    import torch
    from tensordict import TensorDictBase

#: colours of the battery actions 0 charge, 1 hold, 2 discharge: pale tints (blue, grey,
#: orange) that no policy's line has (the agents are green, red and purple), so a cell is never
#: read as a policy.
BATTERY_ACTION_COLORS = ("#92c5de", "#d9d9d9", "#f4a582")
BATTERY_ACTION_NAMES = ("charge", "hold", "discharge")


def plot_battery_trajectories(
    env: Any,
    trajectories: Mapping[str, TensorDictBase],
    alive: Mapping[str, torch.Tensor],
    path: str | Path,
    *,
    episode: int = 0,
) -> Path:
    """Prices, state of charge and actions of every policy over one battery day.

    Top: the hourly price ($/kWh) as bars, each over the hour it applies to. Middle: the state of
    charge (kWh) of each policy at hours 0..24 (the start included), with the capacity dashed; the
    legend gives each policy's daily cost. Bottom: one row of coloured cells per policy, its
    action in each hour (blue charge, light grey hold, orange discharge).

    Args:
        env: the :class:`~rl4eng.plants.battery.env.BatteryEnv` the trajectories come from.
        trajectories: policy name -> TensorDict of batch shape ``(episodes, T)``.
        alive: policy name -> bool ``(episodes, T)`` mask of the steps of the first episode.
        path: PNG file to write.
        episode: which episode (the same start for every policy) to draw.

    Returns:
        The path written.
    """
    check_episode(trajectories, episode)
    hours = int(env.hours)
    names = list(trajectories)
    fig, (ax_price, ax_soc, ax_act) = plt.subplots(
        3,
        1,
        figsize=(9.0, 6.2 + 0.22 * len(names)),
        sharex=True,
        gridspec_kw={"height_ratios": [1.3, 2.5, 0.22 * len(names) + 0.3]},
    )
    prices = to_numpy(env.prices)
    ax_price.bar(
        np.arange(hours), prices, width=0.9, align="edge", color="tab:olive", edgecolor="none"
    )
    ax_price.set_ylabel("price ($/kWh)")
    ax_price.grid(True, axis="y", alpha=0.3)

    # Action cells: NaN marks hours after the episode ended (drawn blank).
    actions = np.full((len(names), hours), np.nan)
    starts = []
    for row, name in enumerate(names):
        traj = trajectories[name]
        n = min(steps_alive(alive, name, episode, traj.batch_size[1]), hours)
        if n == 0:
            continue
        ep = traj[episode, :n]
        charge = np.concatenate(
            [to_numpy(ep["charge"][:1, 0]), to_numpy(ep["next", "charge"][:, 0])]
        )
        starts.append(float(charge[0]))
        cost = -float(ep["next", "reward"].sum())
        ax_soc.plot(
            np.arange(n + 1),
            charge,
            marker="o",
            markersize=3,
            linewidth=1.6,
            label=f"{name}: ${cost:.3f}/day",
            **policy_style(name),
        )
        actions[row, :n] = to_numpy(ep["action"].reshape(n))
    ax_soc.axhline(
        float(env.capacity), color="black", linestyle=":", linewidth=1.2, label="capacity"
    )
    ax_soc.set_ylim(-0.04 * env.capacity, 1.12 * env.capacity)
    ax_soc.set_ylabel("state of charge (kWh)")
    ax_soc.grid(True, alpha=0.3)
    legend(
        ax_soc,
        loc="upper left",
        bbox_to_anchor=(1.01, 1.0),
        borderaxespad=0.0,
        title="daily cost",
        title_fontsize=8,
    )

    cmap = ListedColormap(BATTERY_ACTION_COLORS).with_extremes(bad="white")
    ax_act.imshow(
        np.ma.masked_invalid(actions),
        cmap=cmap,
        vmin=-0.5,
        vmax=2.5,
        aspect="auto",
        interpolation="nearest",
        extent=(0, hours, len(names) - 0.5, -0.5),
    )
    # White separators between the cells, so consecutive equal actions still read as hours.
    for h in range(1, hours):
        ax_act.axvline(h, color="white", linewidth=0.6)
    for r in range(1, len(names)):
        ax_act.axhline(r - 0.5, color="white", linewidth=2.0)
    ax_act.set_yticks(range(len(names)), names, fontsize=8)
    ax_act.set_xlabel("hour of day (h)")
    ax_act.set_xlim(0, hours)
    ax_act.set_xticks(range(0, hours + 1, 3 if hours >= 12 else 1))
    handles = [
        Patch(color=c, label=lbl)
        for c, lbl in zip(BATTERY_ACTION_COLORS, BATTERY_ACTION_NAMES, strict=True)
    ]
    ax_act.legend(
        handles=handles,
        loc="upper left",
        bbox_to_anchor=(1.01, 1.0),
        borderaxespad=0.0,
        fontsize=8,
        title="action",
        title_fontsize=8,
    )
    if starts:
        same = max(starts) - min(starts) < 1e-6
        start_text = f"start charge {starts[0]:.2f} kWh ({starts[0] / env.capacity:.0%})" + (
            "" if same else " (starts differ!)"
        )
    else:
        start_text = "no steps alive"
    ax_price.set_title(f"Battery arbitrage, episode {episode}: {start_text}")
    fig.tight_layout()
    return save_figure(fig, path)
