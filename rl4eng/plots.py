"""The plots shared by every plant: learning curves in score, gap bars, and the figures' helpers.

Each plant draws its own trajectory figure (``rl4eng/plants/<name>/figures.py``) with the helpers
here; its declaration's ``plot_trajectories`` is what the evaluation harness calls.

Every function writes one PNG (dpi 120) and returns its path; nothing is shown on screen, so the
module works on headless machines and inside the evaluation harness. A policy keeps the same
colour in every plot (see :func:`policy_style`), so "pid" in the trajectory plot is the same blue
as "pid" in the gap bars.

Scores are read on two scales: the score itself (0 = the reference baseline, 1 = the optimum) and
the gap to the optimum, ``1 - score``, on a log axis, where 0.98 and 0.997 are far apart.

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

import textwrap  # noqa: E402
from collections.abc import Callable, Mapping, Sequence  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import TYPE_CHECKING, Any  # noqa: E402

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import EngFormatter, MaxNLocator  # noqa: E402

from rl4eng.io import atomic_write  # noqa: E402

# torch, tensordict and torchrl load only where a plot needs them, so that the sweep report
# (which draws from results.json alone) starts in a fraction of a second.
if TYPE_CHECKING:
    import torch
    from tensordict import TensorDictBase

__all__ = [
    "check_episode",
    "legend",
    "gap",
    "plot_gap_bars",
    "plot_learning_curve",
    "plot_learning_curves_by_env",
    "reference_scores",
    "scores_of",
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
    """Save ``fig`` to ``path`` (its format from the suffix) atomically, then close it.

    Through :func:`rl4eng.io.atomic_write`: a kill leaves the old figure, a symbolic link at
    ``path`` is refused rather than written into.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    kind = path.suffix.lstrip(".") or None
    try:
        atomic_write(path, lambda f: fig.savefig(f, format=kind, dpi=DPI, bbox_inches="tight"))
    finally:
        # Close even when saving fails: the harness draws many figures in one process.
        plt.close(fig)
    return path


def to_numpy(x: torch.Tensor) -> np.ndarray:
    return x.detach().cpu().double().numpy()


def state_series(ep: TensorDictBase, key: str) -> np.ndarray:
    """The plant state ``key`` of one episode at every step boundary: the start, then after each step.

    ``ep`` holds ``n`` transitions (batch shape ``(n,)``); the result has ``n + 1`` values.
    """
    return np.concatenate([to_numpy(ep[key][:1, 0]), to_numpy(ep["next", key][:, 0])])


def start_note(starts: list[float], describe: Callable[[float], str]) -> str:
    """The title's note on the common start: ``describe(start)``, flagged if the starts differ."""
    if not starts:
        return "no steps alive"
    same = max(starts) - min(starts) < 1e-6
    return describe(starts[0]) + ("" if same else " (starts differ!)")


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
#: scores below this are off the score panel's scale (one random baseline at -10 would squash
#: every curve that matters into a line at 1); the gap panel, on a log axis, still shows them.
SCORE_FLOOR = -1.0
#: gaps to the optimum at or below this are drawn on it (the optimum to four digits): a log axis
#: has no zero.
GAP_FLOOR = 1e-4
# Reference lines sit below the policies' curves (zorder), so no curve hides under the optimum.
_Z_REFERENCE, _Z_BAND, _Z_CURVE = 1.5, 2.0, 3.0


def gap(score: float | np.ndarray) -> np.ndarray:
    """The gap to the optimum, ``1 - score``, floored at :data:`GAP_FLOOR` for a log axis."""
    return np.maximum(1.0 - np.asarray(score, dtype=float), GAP_FLOOR)


def _reference_lines(ax_score, ax_gap, lines: Mapping[str, float]) -> list[str]:
    """Every reference's score as a horizontal line in both panels; the names left off the score
    panel (below :data:`SCORE_FLOOR`), with their scores."""
    off = []
    for name, value in lines.items():
        if value is None or not np.isfinite(float(value)):
            continue
        value = float(value)
        optimum = name in _OPTIMUM_NAMES
        style = (
            {"color": "black", "linestyle": "--", "linewidth": 1.3}
            if optimum
            else {"color": policy_style(name)["color"], "linestyle": ":", "linewidth": 1.6}
        )
        if value >= SCORE_FLOOR:
            ax_score.axhline(value, label=name, zorder=_Z_REFERENCE, **style)
        else:
            off.append(f"{name} ({value:.2g})")
        if not optimum:  # the optimum's gap is 0: the log axis has no place for it
            ax_gap.axhline(float(gap(value)), label=name, zorder=_Z_REFERENCE, **style)
    return off


def _curve(ax_score, ax_gap, name: str, frames, score, lo=None, hi=None) -> bool:
    """One policy's score curve (and band) in both panels; True if a point fell below the floor."""
    frames = np.asarray(frames, dtype=float)
    score = np.asarray(score, dtype=float)
    color = policy_style(name)["color"]
    low_points = score < SCORE_FLOOR
    shown = np.maximum(score, SCORE_FLOOR)
    line = {"color": color, "marker": "o", "markersize": 3, "linewidth": 1.8, "label": name}
    ax_score.plot(frames, shown, zorder=_Z_CURVE, **line)
    if low_points.any():  # on the panel's floor, marked as below it
        ax_score.plot(
            frames[low_points],
            shown[low_points],
            linestyle="none",
            marker="v",
            markersize=7,
            color=color,
            zorder=_Z_CURVE,
        )
    ax_gap.plot(frames, gap(score), zorder=_Z_CURVE, **line)
    if lo is not None and hi is not None:
        lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
        band = {"color": color, "alpha": 0.2, "linewidth": 0, "zorder": _Z_BAND}
        ax_score.fill_between(
            frames, np.maximum(lo, SCORE_FLOOR), np.maximum(hi, SCORE_FLOOR), **band
        )
        ax_gap.fill_between(frames, gap(hi), gap(lo), **band)
    return bool(low_points.any())


def _format_frames_axis(ax: plt.Axes, *, label: bool = True) -> None:
    # 1.5M instead of 1500000: frame counts span orders of magnitude.
    ax.xaxis.set_major_formatter(EngFormatter(sep=""))
    ax.xaxis.set_major_locator(MaxNLocator(6))
    if label:
        ax.set_xlabel("environment frames")
    ax.grid(True, alpha=0.3)


#: what the gap panel cannot show, said beside it.
GAP_NOTE = f"gap panel: the optimum's gap is 0 (not drawn); gaps ≤ {GAP_FLOOR:g} sit on the floor"


def _format_panels(ax_score, ax_gap) -> None:
    ax_score.set_ylabel("score (0 = reference, 1 = optimum)")
    bottom, top = ax_score.get_ylim()
    ax_score.set_ylim(max(bottom, SCORE_FLOOR - 0.05), max(top, 1.02))
    ax_gap.set_yscale("log")
    ax_gap.set_ylabel("gap to the optimum, 1 − score")
    _format_frames_axis(ax_score, label=False)
    _format_frames_axis(ax_gap)
    ax_gap.grid(True, which="minor", alpha=0.12)


def _panel_notes(off: list[str], clipped: bool) -> list[str]:
    """What the score panel leaves out, in words."""
    notes = []
    if off:
        notes.append(f"not in the score panel (score < {SCORE_FLOOR:g}): {', '.join(off)}")
    if clipped:
        notes.append(f"▼: a point below {SCORE_FLOOR:g}, drawn on the score panel's edge")
    return notes


def _merged_legend_entries(*axes: plt.Axes) -> tuple[list, list[str]]:
    """Legend handles of several panels, each label once (a baseline off one panel is in the other)."""
    entries: dict[str, Any] = {}
    for ax in axes:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            entries.setdefault(label, handle)
    return list(entries.values()), list(entries)


def scores_of(
    history: Sequence[Mapping[str, Any]], references: Mapping[str, float], reference: str
) -> tuple[np.ndarray, np.ndarray] | None:
    """``(frames, score)`` of a learning curve; ``None`` without the reference and the optimum.

    Each point's ``"eval_score"`` where recorded, else its ``"eval_return"`` scored against
    ``references`` (mean returns on the same periodic starts).
    """
    from rl4eng.stats import score

    ref, opt = references.get(reference), references.get("optimal")
    points = sorted(history, key=lambda h: float(h["frames"]))
    frames, scores = [], []
    for h in points:
        value = h.get("eval_score")
        if value is None:
            value = None if None in (ref, opt) else score(float(h["eval_return"]), ref, opt)
            if value is None:
                return None
        frames.append(float(h["frames"]))
        scores.append(float(value))
    return np.array(frames), np.array(scores)


def reference_scores(references: Mapping[str, float], reference: str) -> dict[str, float]:
    """The score of every reference return (the reference 0, the optimum 1); ``{}`` without them."""
    from rl4eng.stats import score

    ref, opt = references.get(reference), references.get("optimal")
    if ref is None or opt is None or score(opt, ref, opt) is None:
        return {}
    return {n: score(float(v), ref, opt) for n, v in references.items() if v is not None}


def plot_learning_curve(
    history: Sequence[Mapping[str, Any]],
    path: str | Path,
    *,
    references: Mapping[str, float],
    reference: str,
    name: str = "agent",
    title: str = "",
) -> Path:
    """Score of one training run against frames, and its gap to the optimum on a log axis.

    Top panel: the score of each periodic evaluation (0 = the reference baseline, 1 = the
    optimum, on the same periodic starts), the baselines' scores as dotted lines and the optimum
    dashed. Bottom panel: the gap to the optimum, ``1 - score``, on a log axis, where 0.98 and
    0.997 are far apart. A baseline below :data:`SCORE_FLOOR` is left off the top panel, and the
    panel says so; points of the curve below it are drawn on its edge as ``▼``.

    Args:
        history: evaluation points, each with ``"frames"`` and ``"eval_return"`` (and
            ``"eval_score"`` where the run recorded it; ``"kept"``: the point whose policy the
            run kept, ``algo.keep_best``, drawn as a star).
        path: PNG file to write.
        references: baseline/optimum name -> mean return on the same periodic starts.
        reference: the baseline that scores 0.
        name: the agent's name (its colour).
        title: figure title.

    Returns:
        The path written.
    """
    curve = scores_of(history, references, reference)
    lines = reference_scores(references, reference)
    if curve is None or not lines:
        raise ValueError(
            f"a learning curve in score needs the returns of {reference!r} and 'optimal' on the "
            "periodic starts"
        )
    fig, (ax_score, ax_gap) = plt.subplots(
        2, 1, figsize=(7.8, 6.4), sharex=True, gridspec_kw={"height_ratios": [1, 1]}
    )
    off = _reference_lines(ax_score, ax_gap, lines)
    clipped = _curve(ax_score, ax_gap, name, *curve)
    kept = [float(h["frames"]) for h in history if h.get("kept")]
    if kept:  # algo.keep_best: the point whose policy the final evaluation judged
        at = int(np.flatnonzero(curve[0] == kept[0])[0])
        ax_score.plot(
            curve[0][at],
            max(curve[1][at], SCORE_FLOOR),
            linestyle="none",
            marker="*",
            markersize=12,
            color=policy_style(name)["color"],
            markeredgecolor="black",
            zorder=_Z_CURVE + 1,
            label="policy kept (best on validation)",
        )
    _format_panels(ax_score, ax_gap)
    ax_score.set_title(title or "Learning curve", fontsize=10)
    handles, labels = _merged_legend_entries(ax_score, ax_gap)
    ax_score.legend(
        handles,
        labels,
        loc="upper left",
        bbox_to_anchor=(1.01, 1.0),
        borderaxespad=0.0,
        fontsize=8,
        framealpha=0.9,
    )
    # What a panel leaves out, in the margin beside it (inside, it would cover the curve).
    for ax, notes in ((ax_score, _panel_notes(off, clipped)), (ax_gap, [GAP_NOTE])):
        if notes:
            ax.text(
                1.01,
                0.0,
                "\n".join(textwrap.fill(n, 30) for n in notes),
                transform=ax.transAxes,
                ha="left",
                va="bottom",
                fontsize=7,
                color="0.3",
            )
    fig.tight_layout()
    return save_figure(fig, path)


def plot_learning_curves_by_env(
    curves: Mapping[str, Mapping[str, Mapping[str, Sequence[float]]]],
    path: str | Path,
    *,
    lines: Mapping[str, Mapping[str, float]] | None = None,
) -> Path:
    """Learning curves in score of every algorithm, one column per env, for the sweep report.

    Each column: the score (top, 0 = reference, 1 = optimum) and the gap to the optimum,
    ``1 - score``, on a log axis (bottom), as in :func:`plot_learning_curve`.

    Args:
        curves: env -> algo -> ``{"frames", "mean", "lo", "hi"}``: scores (lists of equal length;
            ``lo`` and ``hi`` bound the shaded band and may be missing).
        path: PNG file to write.
        lines: env -> name -> score drawn as horizontal lines (``"optimal"`` black dashed,
            baselines dotted in their colour).

    Returns:
        The path written.
    """
    envs = list(curves) or ["(none)"]
    fig, axes = plt.subplots(
        2, len(envs), figsize=(4.9 * len(envs), 7.4), squeeze=False, sharex="col"
    )
    for col, env_name in enumerate(envs):
        ax_score, ax_gap = axes[0, col], axes[1, col]
        off = _reference_lines(ax_score, ax_gap, (lines or {}).get(env_name, {}))
        clipped = False
        for algo, curve in curves.get(env_name, {}).items():
            clipped |= _curve(
                ax_score,
                ax_gap,
                algo,
                curve["frames"],
                curve["mean"],
                curve.get("lo"),
                curve.get("hi"),
            )
        _format_panels(ax_score, ax_gap)
        if col:
            ax_score.set_ylabel("")
            ax_gap.set_ylabel("")
        ax_score.set_title(env_name, fontsize=10)
        handles, labels = _merged_legend_entries(ax_score, ax_gap)
        notes = _panel_notes(off, clipped)
        if handles:
            # Below the panels: inside they would hide the end of the curves, where they matter.
            ax_gap.legend(
                handles,
                labels,
                loc="upper center",
                bbox_to_anchor=(0.5, -0.2),
                ncol=3,
                fontsize=7,
                framealpha=0.9,
                title="\n".join(textwrap.fill(n, 60) for n in notes) or None,
                title_fontsize=7,
            )
    fig.suptitle(
        f"Learning curves in score (mean over seeds, band = 95% CI)\n{GAP_NOTE}", fontsize=10
    )
    fig.tight_layout()
    return save_figure(fig, path)


# ---------------------------------------------------------------------------------- scores
def plot_gap_bars(
    table: Mapping[str, Mapping[str, tuple[float, float, float]]],
    path: str | Path,
) -> Path:
    """Bars of every policy's gap to the optimum, ``1 - score``, on a log axis, one panel per env.

    A score of 0.98 and one of 0.997 differ by a factor of almost 7 here, where score bars would
    both touch 1. The reference baseline's bar reaches 1 (a line marks it); the optimum's gap is
    0 and has no bar (each panel says so), nor has any policy at the optimum to four digits,
    which gets a ``●`` on the floor instead.

    Args:
        table: env -> policy/agent -> ``(score, lo, hi)`` (the 95% CI of the score bounds the
            error bar; NaN: none).
        path: PNG file to write.

    Returns:
        The path written.
    """
    envs = list(table) or ["(none)"]
    widths = [max(3.0, 0.55 * len(table.get(e, {})) + 1.2) for e in envs]
    fig, axes = plt.subplots(
        1,
        len(envs),
        figsize=(sum(widths), 4.6),
        squeeze=False,
        gridspec_kw={"width_ratios": widths},
    )
    for i, (ax, env_name) in enumerate(zip(axes.flat, envs, strict=True)):
        rows = {k: v for k, v in table.get(env_name, {}).items() if k not in _OPTIMUM_NAMES}
        left_off = [k for k in table.get(env_name, {}) if k in _OPTIMUM_NAMES]
        names = list(rows)
        score = np.array([float(rows[k][0]) for k in names])
        lo = np.array([float(rows[k][1]) for k in names])
        hi = np.array([float(rows[k][2]) for k in names])
        height = gap(score)
        # The score's interval, as a gap: the higher score bounds the lower gap.
        err_lo = np.nan_to_num(height - gap(hi), nan=0.0).clip(min=0.0)
        err_hi = np.nan_to_num(gap(lo) - height, nan=0.0).clip(min=0.0)
        x = np.arange(len(names))
        colors = [policy_style(k)["color"] for k in names]
        at_optimum = 1.0 - score <= GAP_FLOOR
        ax.bar(
            x,
            np.where(at_optimum, np.nan, height),
            bottom=GAP_FLOOR / 2,
            color=colors,
            yerr=np.stack([err_lo, err_hi]),
            capsize=3,
            error_kw={"linewidth": 1.0},
        )
        for xi in x[at_optimum]:  # no bar of zero height on a log axis: a dot on the floor
            ax.plot(xi, GAP_FLOOR, marker="o", color=colors[xi], zorder=3, clip_on=False)
        ax.axhline(1.0, color="0.4", linestyle="-", linewidth=1.0, label="reference (score 0)")
        for xi, g, s in zip(x, height, score, strict=True):
            if np.isfinite(g):
                ax.annotate(
                    "0" if 1.0 - s <= GAP_FLOOR else f"{1.0 - s:.2g}",
                    (xi, g),
                    xytext=(0, 3),
                    textcoords="offset points",
                    ha="center",
                    va="bottom",
                    fontsize=7,
                    bbox={"boxstyle": "square,pad=0.1", "facecolor": "white", "edgecolor": "none"},
                )
        ax.set_yscale("log")
        ax.set_ylim(GAP_FLOOR / 2, max(2.0, float(np.nanmax(height, initial=1.0)) * 3))
        ax.set_xticks(x, names, rotation=35, ha="right", fontsize=8)
        # What the panel leaves out, under its title (above the bars, it would cover a label).
        note = f"\n(not drawn: {', '.join(left_off)}, gap 0)" if left_off else ""
        ax.set_title(env_name + note, fontsize=10 if not note else 9)
        ax.set_axisbelow(True)  # the grid behind the bars
        ax.grid(True, axis="y", alpha=0.3)
        ax.grid(True, axis="y", which="minor", alpha=0.1)
        if i == 0:
            ax.set_ylabel("gap to the optimum, 1 − score (log)")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper center", ncol=2, fontsize=8, bbox_to_anchor=(0.5, 1.0))
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    return save_figure(fig, path)
