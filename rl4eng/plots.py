"""The plots a control engineer looks at: trajectories, policies, learning curves, score tables.

Every function writes one PNG (dpi 120) and returns its path; nothing is shown on screen, so the
module works on headless machines and inside the evaluation harness. A policy keeps the same
colour in every plot (see :func:`policy_style`), so "pid" in the trajectory plot is the same blue
as "pid" in the score bars.

Inputs follow the evaluation harness: ``trajectories`` maps a policy name to a TensorDict of batch
shape ``(episodes, T)`` stacked over time from the env's steps (root keys at time ``t`` plus
``"action"``, the step's results under ``"next"``), and ``alive`` maps the same names to a bool
``(episodes, T)`` mask of the steps inside the first episode.
"""

from __future__ import annotations

import matplotlib

# The non-interactive backend must be chosen before pyplot is imported: plots are written to
# files on machines without a display.
matplotlib.use("Agg")

from collections.abc import Mapping, Sequence  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import TYPE_CHECKING, Any  # noqa: E402

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402
from matplotlib.patches import Patch, Rectangle  # noqa: E402
from matplotlib.ticker import EngFormatter, MaxNLocator  # noqa: E402

# torch, tensordict and torchrl load only where a plot needs them, so that the sweep report
# (which draws from results.json alone) starts in a fraction of a second.
if TYPE_CHECKING:
    import torch
    from tensordict import TensorDictBase

__all__ = [
    "gridworld_action_grid",
    "plot_battery_trajectories",
    "plot_gridworld_policies",
    "plot_learning_curve",
    "plot_learning_curves_by_env",
    "plot_score_bars",
    "plot_tank_trajectories",
    "plot_trajectories",
    "policy_style",
]

DPI = 120

#: fixed colours of the policies the project knows, so every plot agrees on them.
POLICY_COLORS: dict[str, str] = {
    "optimal": "black",
    "pid": "tab:blue",
    "pid_tuned": "tab:cyan",
    "hold": "#707070",
    "rule": "tab:orange",
    "rule_tuned": "tab:brown",
    # "lightgrey" itself vanishes on a white background; this is the lightest grey still legible.
    "random": "#b0b0b0",
    "dqn": "tab:green",
    "ppo": "tab:red",
    "qlearning": "tab:purple",
}

# Colours for names not in POLICY_COLORS: the tab10 colours the fixed map leaves free, then a few
# more distinct ones, so that two unknown names in one figure do not share a colour.
_EXTRA_COLORS = (
    "tab:pink",
    "tab:olive",
    "#1f3a93",
    "#008080",
    "#c71585",
    "#b8860b",
    "#4b0082",
    "#556b2f",
)
# Unknown names get the next free extra colour on first sight and keep it for the rest of the
# process, so a harness run that draws several plots colours them consistently.
_ASSIGNED: dict[str, str] = {}

#: colours of the battery actions 0 charge, 1 hold, 2 discharge.
BATTERY_ACTION_COLORS = ("tab:green", "#bdbdbd", "tab:red")
BATTERY_ACTION_NAMES = ("charge", "hold", "discharge")

# Names whose horizontal line marks the optimum (drawn black dashed).
_OPTIMUM_NAMES = ("optimal", "optimum")


def policy_style(name: str) -> dict[str, Any]:
    """Line style of a policy: the same colour (and dashes for the optimum) in every plot.

    Args:
        name: policy or agent name, e.g. ``"pid"``, ``"optimal"``, ``"dqn"``.

    Returns:
        Keyword arguments for ``Axes.plot``: ``color`` and ``linestyle``.
    """
    if name in POLICY_COLORS:
        color = POLICY_COLORS[name]
    else:
        if name not in _ASSIGNED:
            _ASSIGNED[name] = _EXTRA_COLORS[len(_ASSIGNED) % len(_EXTRA_COLORS)]
        color = _ASSIGNED[name]
    linestyle = "--" if name in _OPTIMUM_NAMES else "-"
    return {"color": color, "linestyle": linestyle}


# ---------------------------------------------------------------------------------- helpers
def _save(fig: plt.Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fig.savefig(path, dpi=DPI, bbox_inches="tight")
    finally:
        # Close even when saving fails: the harness draws many figures in one process.
        plt.close(fig)
    return path


def _np(x: torch.Tensor) -> np.ndarray:
    return x.detach().cpu().double().numpy()


def _n_alive(alive: Mapping[str, torch.Tensor] | None, name: str, episode: int, t: int) -> int:
    """Steps of ``episode`` inside its first episode (the mask is a prefix of the time axis)."""
    if alive is None or name not in alive:
        return t
    mask = alive[name][episode].reshape(-1)
    # The first False ends the episode; later True values (none expected) would be a new episode.
    dead = (~mask.bool()).nonzero()
    return int(dead[0]) if len(dead) else int(mask.shape[0])


def _check_episode(trajectories: Mapping[str, TensorDictBase], episode: int) -> None:
    if not trajectories:
        raise ValueError("trajectories is empty: give at least one policy's trajectory")
    for name, traj in trajectories.items():
        if traj.batch_dims != 2:
            raise ValueError(
                f"trajectory {name!r} has batch shape {tuple(traj.batch_size)}: "
                "expected (episodes, T)"
            )
        if not 0 <= episode < traj.batch_size[0]:
            raise ValueError(
                f"episode={episode} is out of range: trajectory {name!r} has "
                f"{traj.batch_size[0]} episodes"
            )


def _legend(ax: plt.Axes, **kwargs: Any) -> None:
    kwargs.setdefault("fontsize", 8)
    kwargs.setdefault("framealpha", 0.9)
    ax.legend(**kwargs)


# ---------------------------------------------------------------------------------- tank
def plot_tank_trajectories(
    env: Any,
    trajectories: Mapping[str, TensorDictBase],
    alive: Mapping[str, torch.Tensor],
    path: str | Path,
    *,
    episode: int = 0,
) -> Path:
    """Level and inflow of every policy over one tank episode, from the same start.

    Top panel: the level (m) of each policy, with the setpoint as a red dashed line. Bottom panel:
    the commanded inflow (m^3/s) of each policy as a step plot (it is held over each ``dt``).

    Args:
        env: the :class:`~rl4eng.envs.tank.TankLevelEnv` the trajectories come from (any batch
            size; only its parameters and :meth:`_inflow_history` are used).
        trajectories: policy name -> TensorDict of batch shape ``(episodes, T)``.
        alive: policy name -> bool ``(episodes, T)`` mask of the steps of the first episode.
        path: PNG file to write.
        episode: which episode (the same start for every policy) to draw.

    Returns:
        The path written.
    """
    _check_episode(trajectories, episode)
    dt = float(env.dt)
    fig, (ax_level, ax_flow) = plt.subplots(
        2, 1, figsize=(8.5, 6.0), sharex=True, gridspec_kw={"height_ratios": [3, 2]}
    )
    starts = []
    t_end = 0.0
    setpoint_drawn = False
    for name, traj in trajectories.items():
        n = _n_alive(alive, name, episode, traj.batch_size[1])
        if n == 0:
            continue
        ep = traj[episode, :n]
        level = np.concatenate([_np(ep["level"][:1, 0]), _np(ep["next", "level"][:, 0])])
        starts.append(float(level[0]))
        time = np.arange(n + 1) * dt
        t_end = max(t_end, float(time[-1]))
        if not setpoint_drawn:
            # The setpoint in force while each step is taken (it may step, see setpoint_steps):
            # a step plot with the last value carried to the end of the horizon.
            sp = _np(ep["setpoint"][:, 0])
            ax_level.step(
                time,
                np.append(sp, sp[-1]),
                where="post",
                color="red",
                linestyle="--",
                linewidth=1.2,
                label="setpoint",
                zorder=1,
            )
            setpoint_drawn = True
        style = policy_style(name)
        ax_level.plot(time, level, label=name, linewidth=1.8, **style)
        inflow = _np(env._inflow_history(ep))
        ax_flow.step(
            time, np.append(inflow, inflow[-1]), where="post", label=name, linewidth=1.5, **style
        )
    if starts:
        same = max(starts) - min(starts) < 1e-6
        start_text = f"start level $h_0$ = {starts[0]:.2f} m" + (
            "" if same else " (starts differ!)"
        )
    else:
        start_text = "no steps alive"
    ax_level.set_title(f"Tank level control, episode {episode}: {start_text}")
    ax_level.set_ylabel("level h (m)")
    ax_level.grid(True, alpha=0.3)
    # One legend, outside the axes so it never hides a trajectory; the inflow panel uses the
    # same colours and needs none.
    _legend(ax_level, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    ax_flow.set_ylabel("inflow $F_{in}$ (m$^3$/s)")
    ax_flow.set_xlabel("time (s)")
    ax_flow.grid(True, alpha=0.3)
    ax_flow.set_xlim(0.0, t_end if t_end > 0 else None)
    max_inflow = float(getattr(env, "max_inflow", 0.0))
    if max_inflow > 0:
        ax_flow.set_ylim(-0.05 * max_inflow, 1.08 * max_inflow)
    fig.tight_layout()
    return _save(fig, path)


# ---------------------------------------------------------------------------------- battery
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
    action in each hour (green charge, grey hold, red discharge).

    Args:
        env: the :class:`~rl4eng.envs.battery.BatteryEnv` the trajectories come from.
        trajectories: policy name -> TensorDict of batch shape ``(episodes, T)``.
        alive: policy name -> bool ``(episodes, T)`` mask of the steps of the first episode.
        path: PNG file to write.
        episode: which episode (the same start for every policy) to draw.

    Returns:
        The path written.
    """
    _check_episode(trajectories, episode)
    hours = int(env.hours)
    names = list(trajectories)
    fig, (ax_price, ax_soc, ax_act) = plt.subplots(
        3,
        1,
        figsize=(9.0, 6.2 + 0.22 * len(names)),
        sharex=True,
        gridspec_kw={"height_ratios": [1.3, 2.5, 0.22 * len(names) + 0.3]},
    )
    prices = _np(env.prices)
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
        n = min(_n_alive(alive, name, episode, traj.batch_size[1]), hours)
        if n == 0:
            continue
        ep = traj[episode, :n]
        charge = np.concatenate([_np(ep["charge"][:1, 0]), _np(ep["next", "charge"][:, 0])])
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
        actions[row, :n] = _np(ep["action"].reshape(n))
    ax_soc.axhline(
        float(env.capacity), color="black", linestyle=":", linewidth=1.2, label="capacity"
    )
    ax_soc.set_ylim(-0.04 * env.capacity, 1.12 * env.capacity)
    ax_soc.set_ylabel("state of charge (kWh)")
    ax_soc.grid(True, alpha=0.3)
    _legend(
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
    return _save(fig, path)


# ---------------------------------------------------------------------------------- grid world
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
        env: a :class:`~rl4eng.envs.gridworld.GridWorldEnv` (any batch size).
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
        env: a :class:`~rl4eng.envs.gridworld.GridWorldEnv`.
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
    return _save(fig, path)


# ---------------------------------------------------------------------------------- learning
def _hlines(ax: plt.Axes, lines: Mapping[str, float] | None) -> None:
    """Horizontal reference returns: the optimum black dashed, baselines dotted in their colour."""
    for name, value in (lines or {}).items():
        if value is None or not np.isfinite(float(value)):
            continue
        if name in _OPTIMUM_NAMES:
            ax.axhline(float(value), color="black", linestyle="--", linewidth=1.4, label=name)
        else:
            ax.axhline(
                float(value),
                color=policy_style(name)["color"],
                linestyle=":",
                linewidth=1.6,
                label=name,
            )


def _format_frames_axis(ax: plt.Axes) -> None:
    # 1.5M instead of 1500000: frame counts span orders of magnitude.
    ax.xaxis.set_major_formatter(EngFormatter(sep=""))
    ax.xaxis.set_major_locator(MaxNLocator(6))
    ax.set_xlabel("environment frames")
    ax.grid(True, alpha=0.3)


def plot_learning_curve(
    history: Sequence[Mapping[str, Any]],
    path: str | Path,
    *,
    baselines: Mapping[str, float] | None = None,
    optimum: float | None = None,
    title: str = "",
) -> Path:
    """Evaluation return of one training run against frames, with baselines and the optimum.

    Args:
        history: evaluation points, each with ``"frames"`` and ``"eval_return"`` and optionally
            ``"eval_return_ci"`` = ``[lo, hi]`` (drawn as a shaded band).
        path: PNG file to write.
        baselines: baseline name -> its return, drawn as dotted horizontal lines.
        optimum: the optimal return, drawn as a black dashed line.
        title: figure title.

    Returns:
        The path written.
    """
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    points = sorted(history, key=lambda h: float(h["frames"]))
    frames = np.array([float(h["frames"]) for h in points])
    returns = np.array([float(h["eval_return"]) for h in points])
    if len(points):
        ax.plot(frames, returns, color="tab:green", marker="o", markersize=3, label="eval return")
        with_ci = [h for h in points if h.get("eval_return_ci") is not None]
        if with_ci:
            ci_frames = np.array([float(h["frames"]) for h in with_ci])
            lo = np.array([float(h["eval_return_ci"][0]) for h in with_ci])
            hi = np.array([float(h["eval_return_ci"][1]) for h in with_ci])
            ax.fill_between(
                ci_frames, lo, hi, color="tab:green", alpha=0.2, linewidth=0, label="95% CI"
            )
    lines = dict(baselines or {})
    if optimum is not None:
        lines["optimum"] = optimum
    _hlines(ax, lines)
    _format_frames_axis(ax)
    ax.set_ylabel("evaluation return")
    ax.set_title(title or "Learning curve")
    _legend(ax, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    return _save(fig, path)


def plot_learning_curves_by_env(
    curves: Mapping[str, Mapping[str, Mapping[str, Sequence[float]]]],
    path: str | Path,
    *,
    lines: Mapping[str, Mapping[str, float]] | None = None,
) -> Path:
    """Learning curves of every algorithm, one panel per env, for the sweep report.

    Args:
        curves: env -> algo -> ``{"frames", "mean", "lo", "hi"}`` (lists of equal length; ``lo``
            and ``hi`` bound the shaded band and may be missing).
        path: PNG file to write.
        lines: env -> name -> return drawn as horizontal lines (``"optimal"``/``"optimum"``
            black dashed, baselines dotted in their colour).

    Returns:
        The path written.
    """
    envs = list(curves) or ["(none)"]
    ncols = min(len(envs), 3)
    nrows = -(-len(envs) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.2 * ncols, 3.9 * nrows), squeeze=False)
    flat = list(axes.flat)
    for ax, env_name in zip(flat, envs, strict=False):
        for algo, curve in curves.get(env_name, {}).items():
            frames = np.asarray(curve["frames"], dtype=float)
            mean = np.asarray(curve["mean"], dtype=float)
            color = policy_style(algo)["color"]
            ax.plot(frames, mean, color=color, linewidth=1.8, label=algo)
            if curve.get("lo") is not None and curve.get("hi") is not None:
                ax.fill_between(
                    frames,
                    np.asarray(curve["lo"], dtype=float),
                    np.asarray(curve["hi"], dtype=float),
                    color=color,
                    alpha=0.2,
                    linewidth=0,
                )
        _hlines(ax, (lines or {}).get(env_name))
        _format_frames_axis(ax)
        ax.set_ylabel("evaluation return")
        ax.set_title(env_name)
        if ax.get_legend_handles_labels()[0]:
            # Below the panel: inside it would hide the end of the curves, where they matter.
            _legend(ax, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=3, fontsize=7)
    for ax in flat[len(envs) :]:
        ax.set_visible(False)
    fig.suptitle("Learning curves (mean over seeds, band = 95% CI)", fontsize=11)
    fig.tight_layout()
    return _save(fig, path)


# ---------------------------------------------------------------------------------- scores
def plot_score_bars(
    table: Mapping[str, Mapping[str, tuple[float, float, float]]],
    path: str | Path,
    *,
    ylabel: str = "score",
) -> Path:
    """Bar chart of the normalised score of every policy, one panel per env, for the sweep report.

    A score of 1 is the optimum and 0 the env's reference baseline; both are drawn as lines.

    Args:
        table: env -> policy/agent -> ``(mean, lo, hi)`` (the 95% CI bounds the error bar).
        path: PNG file to write.
        ylabel: label of the y axis.

    Returns:
        The path written.
    """
    envs = list(table) or ["(none)"]
    width = max(3.2, 0.55 * max((len(table.get(e, {})) for e in envs), default=1) + 1.2)
    fig, axes = plt.subplots(1, len(envs), figsize=(width * len(envs), 4.4), squeeze=False)
    for i, (ax, env_name) in enumerate(zip(axes.flat, envs, strict=True)):
        rows = table.get(env_name, {})
        names = list(rows)
        mean = np.array([float(rows[k][0]) for k in names])
        lo = np.array([float(rows[k][1]) for k in names])
        hi = np.array([float(rows[k][2]) for k in names])
        # A missing CI (one seed) is NaN: draw no error bar rather than fail.
        err = np.nan_to_num(np.stack([mean - lo, hi - mean]).clip(min=0.0), nan=0.0)
        x = np.arange(len(names))
        colors = [policy_style(k)["color"] for k in names]
        ax.bar(x, mean, color=colors, yerr=err, capsize=3, error_kw={"linewidth": 1.0})
        ax.axhline(1.0, color="black", linestyle="--", linewidth=1.2, label="optimum")
        ax.axhline(0.0, color="0.4", linestyle="-", linewidth=1.0, label="reference")
        # Value labels sit beyond the error bar's end, so they never cross it.
        tips = np.where(mean >= 0, mean + err[1], mean - err[0])
        for xi, m, tip in zip(x, mean, tips, strict=True):
            if np.isfinite(m):
                ax.annotate(
                    f"{m:.2f}",
                    (xi, tip),
                    xytext=(0, 3 if m >= 0 else -3),
                    textcoords="offset points",
                    ha="center",
                    va="bottom" if m >= 0 else "top",
                    fontsize=7,
                    # A white box keeps the number legible where it crosses the optimum line.
                    bbox={"boxstyle": "square,pad=0.15", "facecolor": "white", "edgecolor": "none"},
                )
        ax.set_xticks(x, names, rotation=35, ha="right", fontsize=8)
        ax.set_title(env_name)
        ax.grid(True, axis="y", alpha=0.3)
        ax.margins(y=0.12)
        if i == 0:
            ax.set_ylabel(ylabel)
    # One legend for the two reference lines, above the panels where it covers no bar.
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper center", ncol=2, fontsize=8, bbox_to_anchor=(0.5, 1.0))
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    return _save(fig, path)


# ---------------------------------------------------------------------------------- dispatch
def plot_trajectories(
    env: Any,
    trajectories: Mapping[str, TensorDictBase],
    alive: Mapping[str, torch.Tensor],
    out_dir: str | Path,
    *,
    policies: Mapping[str, Any] | None = None,
) -> list[Path]:
    """The env's trajectory plot: what the evaluation harness calls after a rollout.

    Args:
        env: the env the trajectories come from; its ``name`` picks the plot.
        trajectories: policy name -> TensorDict of batch shape ``(episodes, T)``.
        alive: policy name -> bool ``(episodes, T)`` mask of the steps of the first episode.
        out_dir: folder to write into (created if missing).
        policies: policy name -> policy module; needed for the grid world, whose plot shows the
            policies' actions in every cell rather than one path.

    Returns:
        The paths written: ``out_dir/trajectories.png`` for the tank and the battery,
        ``out_dir/policies.png`` for the grid world.

    Raises:
        ValueError: for an env with no trajectory plot, or a grid world without ``policies``.
    """
    out_dir = Path(out_dir)
    if env.name == "tank":
        return [plot_tank_trajectories(env, trajectories, alive, out_dir / "trajectories.png")]
    if env.name == "battery":
        return [plot_battery_trajectories(env, trajectories, alive, out_dir / "trajectories.png")]
    if env.name == "gridworld":
        if policies is None:
            raise ValueError(
                "the grid world plot draws each policy's action per cell: pass policies="
            )
        return [plot_gridworld_policies(env, policies, out_dir / "policies.png")]
    raise ValueError(f"no trajectory plot for env {env.name!r}: expected tank, battery, gridworld")
