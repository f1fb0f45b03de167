"""Writing a report: ``report.md``, ``report.csv`` and its two figures."""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Sequence
from pathlib import Path

from rl4eng.io import atomic_write, refuse_link
from rl4eng.report.read import RunRecord, report_metrics
from rl4eng.report.stats import GroupReport, Report
from rl4eng.stats import score

__all__ = ["REPORT_FILES", "group_table", "provenance_lines", "write_report"]


def _fmt(value: float | None, fmt: str = "{:.3f}") -> str:
    if value is None or not math.isfinite(value):
        return "–"
    return fmt.format(value)


def _fmt_ci(mean: float | None, ci: tuple[float, float] | None, fmt: str = "{:.3f}") -> str:
    if mean is None or not math.isfinite(mean):
        return "–"
    if ci is None or not all(math.isfinite(c) for c in ci):
        return fmt.format(mean)
    return f"{fmt.format(mean)} [{fmt.format(ci[0])}, {fmt.format(ci[1])}]"


def group_table(group: GroupReport) -> str:
    """The markdown table of one env config."""
    metrics = report_metrics(group.plant)
    header = ["policy", "kind", "seeds", "score [95% CI]", "IQM score", "return"]
    header += [m[1] for m in metrics] + ["train (s)"]
    header += [f"P(> `{b}`) [95% CI]" for b in group.baselines]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in group.rows:
        name = f"**`{row.policy}`**" if row.kind == "agent" else f"`{row.policy}`"
        cells = [
            name,
            row.kind,
            str(row.seeds) if row.seeds is not None else "–",
            _fmt_ci(row.score, row.score_ci),
            _fmt(row.score_iqm),
            _fmt(row.return_mean),
        ]
        cells += [_fmt(row.metrics.get(key), fmt) for key, _, fmt in metrics]
        cells.append(_fmt(row.wall_s, "{:.1f}"))
        for b in group.baselines:
            win = row.wins.get(b)
            cells.append(_fmt_ci(win[0], win[1:], "{:.2f}") if win else "–")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _seed_summary(report: Report) -> str:
    counts = [r.seeds for g in report.groups for r in g.rows if r.kind == "agent"]
    if not counts:
        return "no agent rows"
    lo, hi = min(counts), max(counts)
    return (
        f"{lo} seed{'s' if lo != 1 else ''} per agent"
        if lo == hi
        else f"{lo} to {hi} seeds per agent"
    )


def _header(report: Report, out_dir: Path) -> str:
    plants = {g.env: g.plant for g in report.groups}  # in the tables' order
    refs = ", ".join(
        f"{p.get('reference_text') or 'its reference baseline'} for the {p.get('title') or e}"
        for e, p in plants.items()
    )
    sources = ", ".join(f"`{s}`" for s in report.sources) or "–"
    text = [
        "# rl4eng sweep report",
        "",
        f"{len(report.runs)} finished runs from {sources} in {len(report.groups)} env "
        f"config(s), {_seed_summary(report)}; {len(report.skipped)} run folder(s) skipped"
        + (" (listed at the end)." if report.skipped else "."),
        "",
        "How to read the tables:",
        "",
        "- **score** = (R − R_ref) / (R_opt − R_ref), R the mean return over the evaluation "
        f"starts: **0** is the reference baseline ({refs}), **1** the exact optimum (dynamic "
        "programming) of the same plant and action space. Higher is better; above 0 beats the "
        "reference.",
        "- **seeds**: training runs pooled in an agent's row. Its score is the mean of the "
        "per-seed scores; **[95% CI]** is a percentile bootstrap *across seeds* (2000 resamples, "
        "fixed seed; none with one seed, rough with few). **IQM**: interquartile mean of the "
        "per-seed scores.",
        "- **P(> b)**: probability that the agent's return beats baseline b's on the same "
        "evaluation start (ties count ½), pooled over all its seeds × starts; its interval is a "
        "95% bootstrap over those (seed, start) pairs.",
        "- **baselines and the optimum** do not depend on the training seed: every run of an env "
        "config evaluates them on the same starts, so they count once per env config (seeds "
        "“–”, no interval). Each agent is paired with the baselines of its own run.",
        "- return, metrics and train (s) (training wall time, `train.wall_s`) are means over the "
        "seeds.",
    ]
    text += [p["report_note"] for p in plants.values() if p.get("report_note")]
    text += ["", *provenance_lines(report.runs), ""]
    return "\n".join(text) + "\n"


def provenance_lines(runs: Sequence[RunRecord]) -> list[str]:
    """What made the runs (``results.json``'s ``provenance``), and a warning where they differ."""
    from rl4eng.provenance import differences

    records = [r.results.get("provenance") for r in runs]
    known = [p for p in records if isinstance(p, dict)]
    if not known:
        return ["Provenance: none recorded (results.json written before rl4eng recorded it)."]
    first = known[0]
    commit = first.get("commit")
    code = "no git checkout" if commit is None else f"commit `{commit[:10]}`"
    if first.get("dirty"):
        code += " with uncommitted changes"
    versions = ", ".join(f"{k} {v}" for k, v in (first.get("versions") or {}).items())
    lines = [
        f"Provenance (first run): {code}; {versions}; Python {first.get('python')}; "
        f"{first.get('cpu')}, {first.get('threads')} thread(s); {first.get('time')}."
    ]
    diff = differences(records)
    if diff:
        what = "; ".join(
            f"{key}: {', '.join('none recorded' if v is None else str(v) for v in values)}"
            for key, values in diff.items()
        )
        lines.append(
            f"**The runs come from different code or libraries** ({what}): their numbers may "
            "differ for reasons other than the seed."
        )
    return lines


#: the files :func:`write_report` writes into its folder.
REPORT_FILES = ("report.md", "report.csv", "learning_curves.png", "gap_bars.png")


def write_report(report: Report, out_dir: str | Path, *, plots: bool = True) -> list[Path]:
    """Write ``report.md``, ``report.csv`` and (with ``plots``) the two PNGs into ``out_dir``.

    Returns:
        The paths written.

    Raises:
        ConfigError: one of :data:`REPORT_FILES` is a symbolic link (nothing is written).
    """
    out_dir = Path(out_dir)
    for name in REPORT_FILES:  # before any is written: a planted link leaves no half report
        refuse_link(out_dir / name)
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    pictures: dict[str, tuple[Path, str]] = {}
    if plots:
        pictures = _write_plots(report, out_dir)
        written += [p for p, _ in pictures.values()]

    parts = [_header(report, out_dir)]
    for group in report.groups:
        n_runs = sum(len(r.runs) for r in group.rows)
        parts.append(f"## {group.label}\n")
        parts.append(
            f"{n_runs} run{'s' if n_runs != 1 else ''} · {group.episodes} paired evaluation "
            f"starts (eval seed "
            f"{group.eval_seed}) · score 0 = `{group.reference}`, 1 = `optimal`\n"
        )
        parts.append(group_table(group))
        for note in group.notes:
            parts.append(f"> note: {note}\n")
    for key, title in (("curves", "Learning curves"), ("bars", "Gap to the optimum")):
        if key in pictures:
            path, caption = pictures[key]
            parts.append(f"## {title}\n\n![{title}]({path.name})\n\n{caption}\n")
    if report.skipped:
        parts.append("## Skipped run folders\n")
        parts += [f"- `{_rel(s.path, out_dir)}`: {s.reason}" for s in report.skipped]
        parts.append("")
    md = out_dir / "report.md"
    atomic_write(md, "\n".join(parts))
    written.insert(0, md)
    csv_path = out_dir / "report.csv"
    _write_csv(report, csv_path)
    written.insert(1, csv_path)
    return written


def _rel(path: Path, base: Path) -> str:
    try:
        return os.path.relpath(path, base.resolve())
    except ValueError:  # another drive (Windows)
        return str(path)


def _write_csv(report: Report, path: Path) -> None:
    metric_keys = list(dict.fromkeys(m[0] for g in report.groups for m in report_metrics(g.plant)))
    for group in report.groups:
        for row in group.rows:
            metric_keys += [k for k in row.metrics if k not in metric_keys]
    baselines = list(dict.fromkeys(b for g in report.groups for b in g.baselines))
    header = [
        "group",
        "env",
        "action_mode",
        "policy",
        "kind",
        "seeds",
        "score_mean",
        "score_ci_low",
        "score_ci_high",
        "score_iqm",
        "return_mean",
        *metric_keys,
        "train_wall_s",
    ]
    for b in baselines:
        header += [f"p_beats_{b}", f"p_beats_{b}_ci_low", f"p_beats_{b}_ci_high"]

    def num(value: float | None) -> str:
        return "" if value is None or not math.isfinite(value) else repr(float(value))

    rows = io.StringIO(newline="")  # written whole, by the atomic writer
    writer = csv.writer(rows)
    writer.writerow(header)
    for group in report.groups:
        for row in group.rows:
            ci = row.score_ci or (None, None)
            cells = [
                group.label,
                group.env,
                group.action_mode or "",
                row.policy,
                row.kind,
                "" if row.seeds is None else row.seeds,
                num(row.score),
                num(ci[0]),
                num(ci[1]),
                num(row.score_iqm),
                num(row.return_mean),
                *[num(row.metrics.get(k)) for k in metric_keys],
                num(row.wall_s),
            ]
            for b in baselines:
                win = row.wins.get(b)
                cells += [num(v) for v in win] if win else ["", "", ""]
            writer.writerow(cells)
    atomic_write(path, rows.getvalue())


def _write_plots(report: Report, out_dir: Path) -> dict[str, tuple[Path, str]]:
    from rl4eng.plots import SCORE_FLOOR, plot_gap_bars, plot_learning_curves_by_env

    out: dict[str, tuple[Path, str]] = {}
    curves = {g.label: g.curves for g in report.groups if g.curves}
    if curves:
        lines: dict[str, dict[str, float]] = {}
        left_off: list[str] = []
        for g in report.groups:
            ref, opt = g.lines.get(g.reference), g.lines.get("optimal")
            if ref is None or opt is None or score(opt, ref, opt) is None:
                continue
            lines[g.label] = {n: score(v, ref, opt) for n, v in g.lines.items()}
            left_off += [
                f"`{n}` ({g.label}, {v:.2g})" for n, v in lines[g.label].items() if v < SCORE_FLOOR
            ]
        path = plot_learning_curves_by_env(curves, out_dir / "learning_curves.png", lines=lines)
        periodic = sorted({g.periodic_episodes for g in report.groups if g.periodic_episodes})
        caption = (
            "Score during training against environment frames (0 = the reference baseline, 1 = "
            "the optimum; frame 0 is the untrained agent), top, and the gap to the optimum, "
            "1 − score, on a log axis, bottom: mean over seeds, band = 95% bootstrap across "
            "seeds; horizontal lines: the baselines (dotted) and the optimum (dashed) on the same "
            f"periodic evaluation starts ({', '.join(map(str, periodic)) or '?'} starts)."
        )
        if left_off:
            caption += (
                f" Left off the score panels (below {SCORE_FLOOR:g}, shown in the gap panels): "
                f"{', '.join(left_off)}."
            )
        out["curves"] = (path, caption)

    table: dict[str, dict[str, tuple[float, float, float]]] = {}
    for g in report.groups:
        bars = {}
        for row in g.rows:
            if row.score is None:
                continue
            lo, hi = row.score_ci if row.score_ci is not None else (math.nan, math.nan)
            bars[row.policy] = (row.score, lo, hi)
        if bars:
            table[g.label] = bars
    if table:
        path = plot_gap_bars(table, out_dir / "gap_bars.png")
        caption = (
            "Gap to the optimum, 1 − score, per env config on a log axis (the reference baseline "
            "at 1): agents with their 95% bootstrap interval across seeds; baselines without one "
            "(they do not depend on the seed). `optimal` (gap 0) has no bar; a policy at the "
            "optimum to four digits is a dot on the floor."
        )
        out["bars"] = (path, caption)
    return out
