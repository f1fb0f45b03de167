"""The tank's figure: level and inflow of every policy from one common start."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib.pyplot as plt
import numpy as np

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

#: the setpoint's colour: a pale grey that no policy has (see ``rl4eng.plots.POLICY_COLORS``).
SETPOINT_COLOR = "#d0d0d0"


def draw_setpoint(ax: plt.Axes, time: np.ndarray, ep: TensorDictBase) -> None:
    """The setpoint in force while each step of ``ep`` is taken, as a wide pale band.

    A step plot with the last value carried to the end of the horizon (the setpoint may step,
    see ``setpoint_steps``); drawn under the curves, in the colour no policy has.
    """
    sp = to_numpy(ep["setpoint"][:, 0])
    ax.step(
        time,
        np.append(sp, sp[-1]),
        where="post",
        color=SETPOINT_COLOR,
        linestyle="-",
        linewidth=4.0,
        solid_capstyle="butt",
        label="setpoint",
        zorder=1,
    )


def draw_policy(
    ax_level: plt.Axes,
    ax_flow: plt.Axes,
    env: Any,
    time: np.ndarray,
    ep: TensorDictBase,
    name: str,
    *,
    linewidth: float,
    flow_width: float,
    label: bool = True,
) -> None:
    """One policy's level (line, m) and commanded inflow (step plot, m^3/s) over ``ep``."""
    style = policy_style(name)
    ax_level.plot(time, state_series(ep, "level"), label=name, linewidth=linewidth, **style)
    inflow = to_numpy(env._inflow_history(ep))
    ax_flow.step(
        time,
        np.append(inflow, inflow[-1]),
        where="post",
        label=name if label else None,
        linewidth=flow_width,
        **style,
    )


def plot_tank_trajectories(
    env: Any,
    trajectories: Mapping[str, TensorDictBase],
    alive: Mapping[str, torch.Tensor],
    path: str | Path,
    *,
    episode: int = 0,
) -> Path:
    """Level and inflow of every policy over one tank episode, from the same start.

    Top panel: the level (m) of each policy, with the setpoint as a wide pale grey band. Bottom panel:
    the commanded inflow (m^3/s) of each policy as a step plot (it is held over each ``dt``).

    Args:
        env: the :class:`~rl4eng.plants.tank.env.TankLevelEnv` the trajectories come from (any batch
            size; only its parameters and :meth:`_inflow_history` are used).
        trajectories: policy name -> TensorDict of batch shape ``(episodes, T)``.
        alive: policy name -> bool ``(episodes, T)`` mask of the steps of the first episode.
        path: PNG file to write.
        episode: which episode (the same start for every policy) to draw.

    Returns:
        The path written.
    """
    check_episode(trajectories, episode)
    dt = float(env.dt)
    fig, (ax_level, ax_flow) = plt.subplots(
        2, 1, figsize=(8.5, 6.0), sharex=True, gridspec_kw={"height_ratios": [3, 2]}
    )
    starts = []
    t_end = 0.0
    for name, traj in trajectories.items():
        n = steps_alive(alive, name, episode, traj.batch_size[1])
        if n == 0:
            continue
        ep = traj[episode, :n]
        starts.append(float(ep["level"][0, 0]))
        # An episode started later (eval.start with step_count) is drawn at its own times.
        time = (int(ep["step_count"].reshape(-1)[0]) + np.arange(n + 1)) * dt
        t_end = max(t_end, float(time[-1]))
        if len(starts) == 1:
            draw_setpoint(ax_level, time, ep)
        draw_policy(ax_level, ax_flow, env, time, ep, name, linewidth=1.8, flow_width=1.5)
    start_text = start_note(starts, lambda h0: f"start level $h_0$ = {h0:.2f} m")
    ax_level.set_title(f"Tank level control, episode {episode}: {start_text}")
    ax_level.set_ylabel("level h (m)")
    ax_level.grid(True, alpha=0.3)
    # One legend, outside the axes so it never hides a trajectory; the inflow panel uses the
    # same colours and needs none.
    legend(ax_level, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    ax_flow.set_ylabel("inflow $F_{in}$ (m$^3$/s)")
    ax_flow.set_xlabel("time (s)")
    ax_flow.grid(True, alpha=0.3)
    ax_flow.set_xlim(0.0, t_end if t_end > 0 else None)
    max_inflow = float(getattr(env, "max_inflow", 0.0))
    if max_inflow > 0:
        ax_flow.set_ylim(-0.05 * max_inflow, 1.08 * max_inflow)
    fig.tight_layout()
    return save_figure(fig, path)


def tank_inflow_map(env: Any, policy: Any, levels: torch.Tensor, *, step: int = 0) -> torch.Tensor:
    """The inflow (m^3/s) ``policy`` commands at each level of ``levels``, at episode step ``step``.

    Every plant of a batched copy of ``env`` is placed at one level (measured without noise) and
    the policy acts once, deterministically.

    Args:
        env: a :class:`~rl4eng.plants.tank.env.TankLevelEnv` (its setpoint is the one read).
        policy: a TensorDict module that writes ``"action"``.
        levels: levels in m, shape ``(n,)``.
        step: the step of the episode the states are at (the finite-horizon optimum reads it).

    Returns:
        float tensor ``(n,)``.
    """
    import torch
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    batch = env.with_batch(len(levels))
    batch.reset()
    td = batch.place(level=levels, step_count=step)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = policy(td)
    return batch.inflow_of(td.get("action")).reshape(-1).cpu()


def plot_tank_policy_view(
    env: Any, policies: Mapping[str, Any], path: str | Path, *, optimum: Any = None
) -> Path:
    """The inflow each policy chooses over the level (and the setpoint, where it varies).

    A fixed setpoint: one panel, the inflow (m^3/s) against the level (m) for every policy, with
    the setpoint and the inflow that holds it marked. A setpoint that varies (``setpoint_steps``):
    one heat map per policy over level (x) and setpoint (y), each row judged on a tank held at
    that setpoint; the optimum is solved again for each row (``optimum(env_at_setpoint)``). A
    tabular agent (it reads only the level bin) shows its greedy table: one step per bin.

    Args:
        env: the :class:`~rl4eng.plants.tank.env.TankLevelEnv` the policies act on.
        policies: name -> policy (agents and ``"optimal"``; memoryless policies: a PID's action
            depends on its integral, not on the level alone, and is not one map).
        path: PNG file to write.
        optimum: ``env -> policy``, the optimum of a tank with another setpoint (needed where the
            setpoint varies).

    Returns:
        The path written.
    """
    import torch

    levels = torch.linspace(0.0, env.level_max, 201)
    setpoints = sorted({float(v) for v in env.setpoint_schedule.tolist()})
    steps = f"at step 0 of {env.max_steps}"
    if len(setpoints) == 1:
        return _policy_view_at(env, policies, path, levels, setpoints[0], steps)
    return _policy_view_over_setpoints(env, policies, path, levels, setpoints, steps, optimum)


def _policy_view_at(env, policies, path, levels, setpoint: float, steps: str) -> Path:
    """:func:`plot_tank_policy_view` of a fixed setpoint: inflow against level, one panel."""
    from rl4eng.plants.tank.env import steady_state_inflow

    fig, ax = plt.subplots(figsize=(8.0, 4.6))
    ax.axvline(setpoint, color=SETPOINT_COLOR, linewidth=4.0, zorder=1, label="setpoint")
    hold = steady_state_inflow(setpoint, env.outlet_coefficient)
    ax.axhline(
        hold,
        color="0.55",
        linestyle=":",
        linewidth=1.2,
        zorder=1,
        label=f"inflow that holds it ({hold:.3f} m³/s)",
    )
    for name, policy in policies.items():
        inflow = tank_inflow_map(env, policy, levels).numpy()
        # The five flow rates jump between levels: steps; a continuous inflow: a line.
        draw = ax.step if env.discrete_actions else ax.plot
        draw(
            levels.numpy(),
            inflow,
            **({"where": "mid"} if env.discrete_actions else {}),
            linewidth=1.8,
            label=name,
            zorder=3,
            **policy_style(name),
        )
    ax.set_xlabel("level h (m)")
    ax.set_ylabel("inflow $F_{in}$ (m$^3$/s)")
    ax.set_xlim(0.0, env.level_max)
    ax.set_ylim(-0.05 * env.max_inflow, 1.08 * env.max_inflow)
    ax.grid(True, alpha=0.3)
    ax.set_title(f"Tank: the inflow each policy chooses, by level ({steps})", fontsize=10)
    legend(ax, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    return save_figure(fig, path)


def _policy_view_over_setpoints(env, policies, path, levels, setpoints, steps, optimum) -> Path:
    """:func:`plot_tank_policy_view` of a varying setpoint: one heat map per policy."""
    grid = np.linspace(setpoints[0], setpoints[-1], 11)  # one optimum solved per row
    names = list(policies)
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names) + 1.0, 4.2), squeeze=False)
    image = None
    for ax, name in zip(axes.flat, names, strict=True):
        rows = []
        for value in grid:
            params = {**env.params, "setpoint": float(value), "setpoint_steps": []}
            fixed = type(env)(**params, device=env.device)
            policy = policies[name]
            if name == "optimal" and optimum is not None:
                policy = optimum(fixed)
            rows.append(tank_inflow_map(fixed, policy, levels).numpy())
        image = ax.imshow(
            np.stack(rows),
            origin="lower",
            aspect="auto",
            cmap="viridis",
            vmin=0.0,
            vmax=env.max_inflow,
            extent=(0.0, env.level_max, grid[0], grid[-1]),
            interpolation="nearest",
        )
        ax.plot(grid, grid, color="white", linewidth=1.0, linestyle="--")  # level = setpoint
        ax.set_title(name, fontsize=10, color=policy_style(name)["color"])
        ax.set_xlabel("level h (m)")
    axes.flat[0].set_ylabel("setpoint (m)")
    fig.colorbar(image, ax=list(axes.flat), label="inflow $F_{in}$ (m$^3$/s)")
    fig.suptitle(
        f"Tank: inflow by level and setpoint ({steps}; dashed: level = setpoint)", fontsize=10
    )
    return save_figure(fig, path)


def plot_tank_conditions(
    envs: Mapping[str, Any],
    trajectories: Mapping[str, Mapping[str, TensorDictBase]],
    alive: Mapping[str, Mapping[str, torch.Tensor]],
    path: str | Path,
    *,
    policies: list[str],
    episode: int = 0,
) -> Path:
    """A few conditions side by side: the level and inflow of some policies against the setpoint.

    One column per condition (its name as the title), the level (m) on top with the setpoint as
    a pale band (the colour no policy has), the commanded inflow (m^3/s) below; every condition from the same
    start (the evaluation starts are paired across conditions).

    Args:
        envs: condition name -> its tank env (for ``dt`` and the inflow of an action).
        trajectories: condition name -> policy name -> TensorDict ``(episodes, T)``.
        alive: condition name -> policy name -> bool ``(episodes, T)``.
        path: PNG file to write.
        policies: the policies drawn (those a condition lacks are skipped).
        episode: which start to draw.

    Returns:
        The path written.
    """
    names = list(trajectories)
    fig, axes = plt.subplots(
        2,
        len(names),
        figsize=(3.4 * len(names) + 1.6, 5.2),
        sharex=True,
        sharey="row",
        squeeze=False,
        gridspec_kw={"height_ratios": [3, 2]},
    )
    for column, name in enumerate(names):
        env, ax_level, ax_flow = envs[name], axes[0, column], axes[1, column]
        check_episode(trajectories[name], episode)
        dt = float(env.dt)
        drawn = 0
        for policy in policies:
            traj = trajectories[name].get(policy)
            if traj is None:
                continue
            n = steps_alive(alive[name], policy, episode, traj.batch_size[1])
            ep = traj[episode, :n]
            time = np.arange(n + 1) * dt
            if drawn == 0:
                draw_setpoint(ax_level, time, ep)
            draw_policy(
                ax_level, ax_flow, env, time, ep, policy, linewidth=1.6, flow_width=1.2, label=False
            )
            drawn += 1
        ax_level.set_title(name, fontsize=10)
        ax_level.grid(True, alpha=0.3)
        ax_flow.grid(True, alpha=0.3)
        ax_flow.set_xlabel("time (s)")
        ax_flow.set_ylim(-0.05 * env.max_inflow, 1.08 * env.max_inflow)
    axes[0, 0].set_ylabel("level h (m)")
    axes[1, 0].set_ylabel("inflow $F_{in}$ (m$^3$/s)")
    legend(axes[0, -1], loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    return save_figure(fig, path)
