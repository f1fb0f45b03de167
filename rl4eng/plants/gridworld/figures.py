"""The grid world's figure: every policy's greedy action in each cell."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib.pyplot as plt
from matplotlib.patches import Rectangle

from rl4eng.plots import policy_style, save_figure

if TYPE_CHECKING:
    import torch


def _skip_policy(name: str) -> bool:
    # A random policy has no meaningful arrow: its deterministic mode is arbitrary.
    return name.lower().startswith("random")


def _action_index(action: torch.Tensor, n_cells: int, n_actions: int) -> torch.Tensor:
    """Action indices ``(n_cells,)`` from an index tensor or a one-hot / score tensor."""
    import torch

    if action.dtype.is_floating_point or action.dtype == torch.bool:
        if action.dim() >= 2 and action.shape[-1] == n_actions:
            # One-hot (or action-value) layout: the chosen action is the largest entry.
            return action.reshape(n_cells, n_actions).float().argmax(-1)
        action = action.round()
    return action.reshape(n_cells).long()


def gridworld_action_grid(env: Any, policy: Any) -> torch.Tensor:
    """The deterministic action of ``policy`` in every cell of ``env``'s grid world.

    Builds a batched copy of the env with one plant per cell, places plant ``y * size + x`` at
    cell ``(x, y)`` and runs the policy once in deterministic exploration mode.

    Args:
        env: a :class:`~rl4eng.plants.gridworld.env.GridWorldEnv` (any batch size).
        policy: a TensorDict module that writes ``"action"`` (0 up, 1 right, 2 down, 3 left).

    Returns:
        int64 tensor ``(size, size)`` indexed ``[y, x]``.
    """
    import torch
    from tensordict import TensorDict, TensorDictBase
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    size = int(env.size)
    n = size * size
    genv = env.with_batch(n)
    genv.reset()
    cells = torch.arange(n, device=genv.device)
    genv.position[:] = torch.stack([cells % size, cells // size], dim=-1)
    # _observe rebuilds every key (observation, state, position) from the new positions; the done
    # flags are added as EngineeringEnv._reset does.
    out = genv._observe()
    false = torch.zeros((n, 1), dtype=torch.bool, device=genv.device)
    out.update(done=false, terminated=false.clone(), truncated=false.clone())
    td = TensorDict(out, batch_size=genv.batch_size, device=genv.device)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        result = policy(td)
    if not isinstance(result, TensorDictBase):
        result = td
    action = _action_index(result.get("action"), n, 4)
    return action.reshape(size, size).cpu()


def _draw_grid(
    ax: plt.Axes, env: Any, actions: torch.Tensor | None, title: str, title_color: str = "black"
) -> None:
    size = int(env.size)
    special = {tuple(env.goal): ("G", "#c7e9c0"), tuple(env.pit): ("X", "#fcbba1")}
    for (x, y), (_, face) in special.items():
        ax.add_patch(Rectangle((x - 0.5, y - 0.5), 1, 1, facecolor=face, edgecolor="none"))
    sx, sy = env.start
    ax.add_patch(Rectangle((sx - 0.5, sy - 0.5), 1, 1, facecolor="#deebf7", edgecolor="none"))
    for k in range(size + 1):
        ax.axhline(k - 0.5, color="0.6", linewidth=0.8)
        ax.axvline(k - 0.5, color="0.6", linewidth=0.8)
    for (x, y), (text, _) in special.items():
        color = "darkgreen" if text == "G" else "darkred"
        ax.text(x, y, text, ha="center", va="center", fontsize=16, weight="bold", color=color)
    ax.text(sx - 0.42, sy + 0.42, "S", ha="left", va="top", fontsize=8, color="navy")
    if actions is not None:
        moves = ((0, 1), (1, 0), (0, -1), (-1, 0))
        for y in range(size):
            for x in range(size):
                if (x, y) in special:
                    continue  # terminal cells: the episode ends there, no action is taken
                a = int(actions[y, x])
                if not 0 <= a < 4:
                    ax.text(x, y, "?", ha="center", va="center", fontsize=12)
                    continue
                dx, dy = moves[a]
                ax.annotate(
                    "",
                    xy=(x + 0.32 * dx, y + 0.32 * dy),
                    xytext=(x - 0.32 * dx, y - 0.32 * dy),
                    arrowprops={"arrowstyle": "-|>", "color": "0.15", "linewidth": 1.6},
                )
    ax.set_xlim(-0.5, size - 0.5)
    # Default (non-inverted) y axis: row y = size - 1 is drawn on top, as in the chapter.
    ax.set_ylim(-0.5, size - 0.5)
    ax.set_aspect("equal")
    ax.set_xticks(range(size))
    ax.set_yticks(range(size))
    ax.tick_params(length=0, labelsize=8)
    ax.set_xlabel("x", fontsize=9)
    ax.set_ylabel("y", fontsize=9)
    ax.set_title(title, fontsize=10, color=title_color)
    for spine in ax.spines.values():
        spine.set_visible(False)


def plot_gridworld_policies(env: Any, policies: Mapping[str, Any], path: str | Path) -> Path:
    """One small grid per policy with its action arrow in each cell.

    The goal ("G", green), the pit ("X", red) and the start ("S", blue) are marked; the y axis
    points up. Policies named "random..." are skipped (their arrows mean nothing); with none left
    the bare grid is drawn.

    Args:
        env: a :class:`~rl4eng.plants.gridworld.env.GridWorldEnv`.
        policies: policy name -> TensorDict module writing ``"action"``.
        path: PNG file to write.

    Returns:
        The path written.
    """
    drawn = {name: p for name, p in policies.items() if not _skip_policy(name)}
    grids = {name: gridworld_action_grid(env, p) for name, p in drawn.items()}
    n = max(len(grids), 1)
    ncols = min(n, 4)
    nrows = -(-n // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(2.9 * ncols, 3.1 * nrows + 0.4), squeeze=False)
    flat = list(axes.flat)
    if grids:
        for ax, (name, grid) in zip(flat, grids.items(), strict=False):
            _draw_grid(ax, env, grid, name, policy_style(name)["color"])
    else:
        _draw_grid(flat[0], env, None, "no deterministic policy")
    for ax in flat[n:]:
        ax.set_visible(False)
    fig.suptitle("Grid world: greedy action per cell", fontsize=11)
    fig.tight_layout()
    return save_figure(fig, path)
