"""The plots shared by every plant: learning curves and score bars, and the figures' helpers.

Each plant draws its own trajectory figure (``rl4eng/plants/<name>/figures.py``) with the helpers
here; its declaration's ``plot_trajectories`` is what the evaluation harness calls.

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
from matplotlib.ticker import EngFormatter, MaxNLocator  # noqa: E402

# torch, tensordict and torchrl load only where a plot needs them, so that the sweep report
# (which draws from results.json alone) starts in a fraction of a second.
if TYPE_CHECKING:
    import torch
    from tensordict import TensorDictBase

__all__ = [
    "check_episode",
    "legend",
    "plot_learning_curve",
    "plot_learning_curves_by_env",
    "plot_score_bars",
    "policy_style",
    "save_figure",
    "steps_alive",
    "to_numpy",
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
def save_figure(fig: plt.Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fig.savefig(path, dpi=DPI, bbox_inches="tight")
    finally:
        # Close even when saving fails: the harness draws many figures in one process.
        plt.close(fig)
    return path


def to_numpy(x: torch.Tensor) -> np.ndarray:
    return x.detach().cpu().double().numpy()


def steps_alive(alive: Mapping[str, torch.Tensor] | None, name: str, episode: int, t: int) -> int:
    """Steps of ``episode`` inside its first episode (the mask is a prefix of the time axis)."""
    if alive is None or name not in alive:
        return t
    mask = alive[name][episode].reshape(-1)
    # The first False ends the episode; later True values (none expected) would be a new episode.
    dead = (~mask.bool()).nonzero()
    return int(dead[0]) if len(dead) else int(mask.shape[0])


def check_episode(trajectories: Mapping[str, TensorDictBase], episode: int) -> None:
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


def legend(ax: plt.Axes, **kwargs: Any) -> None:
    kwargs.setdefault("fontsize", 8)
    kwargs.setdefault("framealpha", 0.9)
    ax.legend(**kwargs)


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
    legend(ax, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    return save_figure(fig, path)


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
            legend(ax, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=3, fontsize=7)
    for ax in flat[len(envs) :]:
        ax.set_visible(False)
    fig.suptitle("Learning curves (mean over seeds, band = 95% CI)", fontsize=11)
    fig.tight_layout()
    return save_figure(fig, path)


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
    return save_figure(fig, path)
