"""The battery's figure: prices, charge and actions of every policy over one day."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.colors import ListedColormap
from matplotlib.patches import Patch

from rl4eng.plots import (
    check_episode,
    legend,
    policy_style,
    save_figure,
    start_note,
    state_series,
    steps_alive,
    to_numpy,
)

if TYPE_CHECKING:
    import torch
    from tensordict import TensorDictBase

#: colours of the battery actions 0 charge, 1 hold, 2 discharge: pale tints (blue, grey,
#: orange) that no policy's line has (the agents are green, red and purple), so a cell is never
#: read as a policy.
BATTERY_ACTION_COLORS = ("#92c5de", "#d9d9d9", "#f4a582")
BATTERY_ACTION_NAMES = ("charge", "hold", "discharge")


def action_legend(ax, *, x: float) -> None:
    """The legend of the action colours (charge, hold, discharge), outside ``ax`` at ``x``."""
    handles = [
        Patch(color=c, label=lbl)
        for c, lbl in zip(BATTERY_ACTION_COLORS, BATTERY_ACTION_NAMES, strict=True)
    ]
    ax.legend(
        handles=handles,
        loc="upper left",
        bbox_to_anchor=(x, 1.0),
        borderaxespad=0.0,
        fontsize=8,
        title="action",
        title_fontsize=8,
    )


def finish_charge_axes(ax, capacity: float, *, cost_title: str) -> None:
    """The state-of-charge panel's capacity line, limits, label, grid and cost legend.

    Args:
        ax: the panel the policies' charge curves were drawn on (each labelled with its cost).
        capacity: the battery's capacity (kWh), drawn as a dotted line.
        cost_title: the legend's title, what the labels' costs are (e.g. ``"daily cost"``).
    """
    ax.axhline(capacity, color="black", linestyle=":", linewidth=1.2, label="capacity")
    ax.set_ylim(-0.04 * capacity, 1.12 * capacity)
    ax.set_ylabel("state of charge (kWh)")
    ax.grid(True, alpha=0.3)
    legend(
        ax,
        loc="upper left",
        bbox_to_anchor=(1.01, 1.0),
        borderaxespad=0.0,
        title=cost_title,
        title_fontsize=8,
    )


def draw_action_cells(ax, actions: np.ndarray, names: Sequence[str], *, hour_lines=()) -> None:
    """One row of coloured cells per policy, its action in each hour, with the action legend.

    ``actions`` is ``(policies, hours)`` (NaN where a policy's episode had ended); white lines
    separate the rows and, at ``hour_lines``, the hours. Shared by the battery plants' figures.
    """
    hours = actions.shape[1]
    cmap = ListedColormap(BATTERY_ACTION_COLORS).with_extremes(bad="white")
    ax.imshow(
        np.ma.masked_invalid(actions),
        cmap=cmap,
        vmin=-0.5,
        vmax=2.5,
        aspect="auto",
        interpolation="nearest",
        extent=(0, hours, len(names) - 0.5, -0.5),
    )
    for h in hour_lines:
        ax.axvline(h, color="white", linewidth=0.6)
    for r in range(1, len(names)):
        ax.axhline(r - 0.5, color="white", linewidth=2.0)
    ax.set_yticks(range(len(names)), names, fontsize=8)
    ax.set_xlim(0, hours)
    action_legend(ax, x=1.01)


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
        n = steps_alive(alive, name, episode, traj.batch_size[1])
        # A day started later (eval.start with step_count) is drawn at its own hours.
        first = int(traj[episode, 0]["hour"].reshape(-1)[0]) if n else 0
        n = min(n, hours - first)
        if n <= 0:
            continue
        ep = traj[episode, :n]
        charge = state_series(ep, "charge")
        starts.append(float(charge[0]))
        cost = -float(ep["next", "reward"].sum())
        ax_soc.plot(
            first + np.arange(n + 1),
            charge,
            marker="o",
            markersize=3,
            linewidth=1.6,
            label=f"{name}: ${cost:.3f}/day",
            **policy_style(name),
        )
        actions[row, first : first + n] = to_numpy(ep["action"].reshape(n))
    finish_charge_axes(ax_soc, float(env.capacity), cost_title="daily cost")

    # White separators between the cells, so consecutive equal actions still read as hours.
    draw_action_cells(ax_act, actions, names, hour_lines=range(1, hours))
    ax_act.set_xlabel("hour of day (h)")
    ax_act.set_xticks(range(0, hours + 1, 3 if hours >= 12 else 1))
    start_text = start_note(
        starts, lambda c0: f"start charge {c0:.2f} kWh ({c0 / env.capacity:.0%})"
    )
    ax_price.set_title(f"Battery arbitrage, episode {episode}: {start_text}")
    fig.tight_layout()
    return save_figure(fig, path)


def battery_action_map(env: Any, policy: Any, charges: torch.Tensor) -> torch.Tensor:
    """The action ``policy`` takes at every (charge, hour): int64 ``(len(charges), hours)``.

    Every plant of a batched copy of ``env`` is placed at one charge (kWh) and hour, and the
    policy acts once, deterministically.
    """
    import torch
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    hours = int(env.hours)
    charge = charges.repeat_interleave(hours)
    hour = torch.arange(hours).repeat(len(charges))
    batch = env.with_batch(len(charge))
    batch.reset()
    td = batch.place(charge=charge, step_count=hour)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = policy(td)
    return td.get("action").reshape(len(charges), hours).cpu()


def _effect(env: Any, charges: torch.Tensor, actions: np.ndarray) -> np.ndarray:
    """What each action does at each charge: the (charge after, grid energy) pair, as complex."""
    import torch

    charge = charges.unsqueeze(-1).expand(-1, actions.shape[1])
    after, grid = env.dynamics(charge, torch.as_tensor(actions))
    return (after + 1j * grid).numpy()


def plot_battery_policy_view(env: Any, policies: Mapping[str, Any], path: str | Path) -> Path:
    """The action each policy takes over hour (x) and state of charge (y), beside the optimum's.

    One map per policy in the action colours of the trajectory figure. Where a policy's action
    differs from the optimum's, its cell carries a dot. A tabular agent (Q-learning) reads its
    charge bin: its map is its greedy Q-table, one block per bin and hour.

    Args:
        env: the :class:`~rl4eng.plants.battery.env.BatteryEnv` the policies act on.
        policies: name -> policy (agents and ``"optimal"``).
        path: PNG file to write.

    Returns:
        The path written.
    """
    import torch

    hours = int(env.hours)
    charges = torch.linspace(0.0, float(env.capacity), 41)
    step = float(charges[1] - charges[0])
    maps = {name: battery_action_map(env, p, charges).numpy() for name, p in policies.items()}
    best = maps.get("optimal")
    cmap = ListedColormap(BATTERY_ACTION_COLORS)
    fig, axes = plt.subplots(
        1, len(maps), figsize=(4.3 * len(maps) + 1.4, 4.4), squeeze=False, sharey=True
    )
    extent = (0, hours, -step / 2, float(env.capacity) + step / 2)
    for ax, (name, actions) in zip(axes.flat, maps.items(), strict=True):
        ax.imshow(
            actions,
            origin="lower",
            aspect="auto",
            cmap=cmap,
            vmin=-0.5,
            vmax=2.5,
            interpolation="nearest",
            extent=extent,
        )
        title = name
        if best is not None and name != "optimal":
            # Another action with the same effect (discharging an empty battery is holding) is
            # no difference.
            differ = _effect(env, charges, actions) != _effect(env, charges, best)
            rows, cols = np.nonzero(differ)
            ax.plot(
                cols + 0.5,
                charges.numpy()[rows],
                linestyle="none",
                marker=".",
                markersize=2.5,
                color="black",
            )
            title += f"\n(dots: not what the optimum does, {differ.mean():.0%} of the cells)"
        ax.set_title(title, fontsize=9, color=policy_style(name)["color"])
        ax.set_xlabel("hour of day (h)")
        ax.set_xticks(range(0, hours + 1, 3 if hours >= 12 else 1))
    axes.flat[0].set_ylabel("state of charge (kWh)")
    action_legend(axes.flat[-1], x=1.02)
    fig.suptitle("Battery: the action each policy takes, by hour and state of charge", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)
