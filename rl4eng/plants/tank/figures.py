"""The tank's figure: level and inflow of every policy from one common start."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib.pyplot as plt
import numpy as np

from rl4eng.plots import check_episode, legend, policy_style, save_figure, steps_alive, to_numpy

if TYPE_CHECKING:
    import torch
    from tensordict import TensorDictBase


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
    setpoint_drawn = False
    for name, traj in trajectories.items():
        n = steps_alive(alive, name, episode, traj.batch_size[1])
        if n == 0:
            continue
        ep = traj[episode, :n]
        level = np.concatenate([to_numpy(ep["level"][:1, 0]), to_numpy(ep["next", "level"][:, 0])])
        starts.append(float(level[0]))
        time = np.arange(n + 1) * dt
        t_end = max(t_end, float(time[-1]))
        if not setpoint_drawn:
            # The setpoint in force while each step is taken (it may step, see setpoint_steps):
            # a step plot with the last value carried to the end of the horizon.
            sp = to_numpy(ep["setpoint"][:, 0])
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
        inflow = to_numpy(env._inflow_history(ep))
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
    a red dashed step line, the commanded inflow (m^3/s) below; every condition from the same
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
        setpoint_drawn = False
        for policy in policies:
            traj = trajectories[name].get(policy)
            if traj is None:
                continue
            n = steps_alive(alive[name], policy, episode, traj.batch_size[1])
            ep = traj[episode, :n]
            level = np.concatenate(
                [to_numpy(ep["level"][:1, 0]), to_numpy(ep["next", "level"][:, 0])]
            )
            time = np.arange(n + 1) * dt
            if not setpoint_drawn:
                sp = to_numpy(ep["setpoint"][:, 0])
                ax_level.step(
                    time,
                    np.append(sp, sp[-1]),
                    where="post",
                    color="red",
                    linestyle="--",
                    linewidth=1.2,
                    label="setpoint",
                )
                setpoint_drawn = True
            style = policy_style(policy)
            ax_level.plot(time, level, label=policy, linewidth=1.6, **style)
            inflow = to_numpy(env._inflow_history(ep))
            ax_flow.step(time, np.append(inflow, inflow[-1]), where="post", linewidth=1.2, **style)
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
