"""The report's statistics: runs grouped by env config, one row per policy, seeds pooled.

Runs are grouped by env config: the plant, its action space, the evaluation set and the
per-start returns of the reference baseline and the optimum. Baselines and the optimum do not
depend on the training seed, so they count once per env config, while each agent is paired with
the baselines of its own run. All intervals are 95% percentile bootstraps with a fixed seed
(:mod:`rl4eng.stats`):

* score interval: across seeds (one score per seed, the seed is the unit that is resampled);
* P(agent > baseline): over the pooled (seed, evaluation start) pairs of the agent's and the
  baseline's per-episode returns (same index = same start), ties counting one half.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rl4eng.report.read import ReportError, RunRecord, Skipped, find_runs, report_metrics
from rl4eng.stats import bootstrap_ci, interquartile_mean, score, win_outcomes

__all__ = ["GroupReport", "Report", "Row", "build_report", "load_report"]


@dataclass
class Row:
    """One row of an env config's table: a learning agent (seeds pooled), a baseline or the optimum."""

    policy: str
    kind: str  # "agent", "baseline" or "optimum"
    seeds: int | None
    score: float | None
    score_ci: tuple[float, float] | None
    score_iqm: float | None
    return_mean: float
    metrics: dict[str, float]
    wall_s: float | None = None
    #: baseline -> (P(agent beats it on a paired start), CI low, CI high); agents only.
    wins: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    algo: str | None = None
    runs: list[RunRecord] = field(default_factory=list)


@dataclass
class GroupReport:
    """The table of one env config (env parameters and evaluation set)."""

    label: str
    env: str
    #: the plant's declaration (``Plant.describe()``, from the runs' ``results.json``).
    plant: dict[str, Any]
    action_mode: str | None
    reference: str
    episodes: int
    eval_seed: Any
    rows: list[Row]
    baselines: list[str]
    #: agent row -> learning curve in score {"frames", "mean", "lo", "hi"} (mean over seeds).
    curves: dict[str, dict[str, list[float]]]
    #: baseline/optimum -> mean return on the periodic evaluation starts (the curves' scale).
    lines: dict[str, float]
    periodic_episodes: int | None
    notes: list[str] = field(default_factory=list)

    def row(self, policy: str) -> Row | None:
        """The row of ``policy`` (an agent's label, a baseline or ``"optimal"``)."""
        return next((r for r in self.rows if r.policy == policy), None)

    def agent_rows(self, algo: str) -> list[Row]:
        """The rows of algorithm ``algo`` (several when runs differ in hyperparameters)."""
        return [r for r in self.rows if r.kind == "agent" and r.algo == algo]


@dataclass
class Report:
    """Everything ``report.md`` and ``report.csv`` show."""

    groups: list[GroupReport]
    runs: list[RunRecord]
    skipped: list[Skipped]
    sources: list[str]


def _mean(values: Sequence[float]) -> float:
    return float(np.mean(np.asarray(values, dtype=np.float64)))


def _ci(values: Sequence[float]) -> tuple[float, float]:
    """95% bootstrap interval of the mean; NaN with fewer than two values (no spread to resample)."""
    if len(values) < 2:
        return math.nan, math.nan
    return bootstrap_ci(np.asarray(values, dtype=np.float64))


def _wins(pairs: list[tuple[np.ndarray, np.ndarray]]) -> tuple[float, float, float]:
    """P(a > b) over pooled paired returns (ties one half) and its bootstrap interval."""
    a = np.concatenate([p[0] for p in pairs])
    b = np.concatenate([p[1] for p in pairs])
    # One outcome per (seed, start) pair: the mean of these is the win probability, so the usual
    # bootstrap of a mean gives its interval.
    outcome = win_outcomes(a, b)
    low, high = bootstrap_ci(outcome) if len(outcome) > 1 else (math.nan, math.nan)
    return float(outcome.mean()), low, high


def _flat(config: Any, prefix: str = "") -> dict[str, str]:
    if not isinstance(config, dict):
        return {prefix.rstrip("."): json.dumps(config)} if prefix else {}
    out: dict[str, str] = {}
    for key, value in config.items():
        out.update(_flat(value, f"{prefix}{key}."))
    return out


def _differing(items: Sequence[dict[str, str]]) -> list[str]:
    keys = sorted(set().union(*items)) if items else []
    return [k for k in keys if len({item.get(k) for item in items}) > 1]


def _variant_labels(runs: Sequence[RunRecord]) -> list[str]:
    """Row label of each run: the algorithm, plus the hyperparameters that differ between its runs.

    An Optuna search or a sweep over ``algo.lr`` gives one row per configuration instead of pooling
    different agents as if they were seeds of one.
    """
    labels = [r.algo for r in runs]
    for algo in sorted(set(labels)):
        idx = [i for i, r in enumerate(runs) if r.algo == algo]
        algo_cfgs = [_flat((runs[i].config or {}).get("algo", {})) for i in idx]
        keys = _differing(algo_cfgs)
        if keys:
            for i, cfg in zip(idx, algo_cfgs, strict=True):
                desc = ", ".join(f"{k}={cfg.get(k, '?')}" for k in keys)
                labels[i] = f"{algo} ({desc})"
    return labels


def _group_key(run: RunRecord) -> str:
    """Runs with the same key are one paired comparison: same starts, same reference and optimum.

    The key is the plant and action space, the evaluation set, and the per-start returns of the
    reference baseline and the optimum themselves, rather than every env parameter: a per-pair
    config may change what only the agent observes (the tabular agents' ``n_level_bins`` or
    ``n_charge_bins``), which leaves the comparison unchanged, while any parameter of the plant
    changes those returns and so makes another group.
    """
    params = run.results.get("env_params") or {}
    policies = run.results["policies"]

    def fingerprint(name: str) -> list[float] | None:
        entry = policies.get(name)
        return None if entry is None else [float(f"{r:.9g}") for r in entry["returns"]]

    key = {
        "env": run.env,
        "action_mode": params.get("action_mode"),
        "eval": run.results.get("eval"),
        "reference": fingerprint(str(run.results["reference"])),
        "optimal": fingerprint("optimal"),
    }
    return json.dumps(key, sort_keys=True, default=str)


def _env_params(run: RunRecord) -> dict[str, str]:
    return _flat({"env": run.results.get("env_params") or {}, "eval": run.results.get("eval")})


def _group_labels(groups: dict[str, list[RunRecord]]) -> dict[str, str]:
    """Readable, unique labels: "tank (discrete)", plus what differs when that is not enough."""
    base = {}
    for key, runs in groups.items():
        mode = (runs[0].results.get("env_params") or {}).get("action_mode")
        base[key] = runs[0].env + (f" ({mode})" if mode else "")
    labels = dict(base)
    for name in sorted(set(base.values())):
        keys = [k for k, v in base.items() if v == name]
        if len(keys) < 2:
            continue
        # What differs between the groups' runs and is the same within each group.
        params = {k: [_env_params(r) for r in groups[k]] for k in keys}
        within = {d for k in keys for d in _differing(params[k])}
        firsts = [params[k][0] for k in keys]
        diff = [d for d in _differing(firsts) if d not in within and d != "env.name"]
        for i, (key, desc) in enumerate(zip(keys, firsts, strict=True)):
            extra = ", ".join(f"{d}={desc.get(d, '?')}" for d in diff) or f"#{i + 1}"
            labels[key] = f"{name}, {extra}"
    return labels


def _observation_note(runs: Sequence[RunRecord], labels: Sequence[str]) -> str | None:
    """A note on env parameters that differ inside one group (they leave the comparison alone)."""
    params = [_env_params(r) for r in runs]
    keys = [k for k in _differing(params) if not k.startswith("eval.")]
    if not keys:
        return None
    parts = []
    for key in keys:
        by_row: dict[str, set[str]] = {}
        for label, p in zip(labels, params, strict=True):
            by_row.setdefault(label, set()).add(p.get(key, "default"))
        values = "; ".join(f"{lab}: {', '.join(sorted(v))}" for lab, v in sorted(by_row.items()))
        parts.append(f"`{key}` ({values})")
    return (
        f"runs differ in {', '.join(parts)}, yet the reference's and the optimum's returns are "
        "identical on every start, so all rows are one comparison (such a setting typically "
        "changes only what the agent observes, like a tabular agent's discretisation)."
    )


def _run_scores(run: RunRecord) -> list[tuple[float, float]]:
    """``(frames, score)`` of a run's learning curve (its periodic evaluations)."""
    periodic = run.results.get("periodic_eval") or {}
    refs = {k: float(v) for k, v in (periodic.get("references") or {}).items() if v is not None}
    ref, opt = refs.get(str(run.results["reference"])), refs.get("optimal")
    points = []
    for h in run.results.get("history") or []:
        if not isinstance(h, dict) or "frames" not in h:
            continue
        value = h.get("eval_score")
        if value is None and h.get("eval_return") is not None and None not in (ref, opt):
            value = score(float(h["eval_return"]), ref, opt)
        if value is not None:
            points.append((float(h["frames"]), float(value)))
    return sorted(points)


def _curve(runs: Sequence[RunRecord]) -> dict[str, list[float]] | None:
    """Mean learning curve in score over seeds, with a 95% bootstrap band across seeds."""
    histories = [np.asarray(p) for p in map(_run_scores, runs) if p]
    if not histories:
        return None
    grid = np.unique(np.concatenate([h[:, 0] for h in histories]))
    # Seeds evaluate at the same frames with the same config; interpolate anyway so that runs with
    # other intervals still average, each only inside the frames it covers.
    values = np.full((len(histories), len(grid)), np.nan)
    for i, h in enumerate(histories):
        inside = (grid >= h[0, 0]) & (grid <= h[-1, 0])
        values[i, inside] = np.interp(grid[inside], h[:, 0], h[:, 1])
    mean, lo, hi = [], [], []
    for column in values.T:
        column = column[np.isfinite(column)]
        mean.append(float(column.mean()))
        low, high = _ci(column)
        lo.append(low if math.isfinite(low) else mean[-1])
        hi.append(high if math.isfinite(high) else mean[-1])
    return {"frames": grid.tolist(), "mean": mean, "lo": lo, "hi": hi}


def _metric_means(entries: Sequence[dict[str, Any]], keys: Sequence[str]) -> dict[str, float]:
    out = {}
    for key in keys:
        values = [e.get("metrics", {}).get(key) for e in entries]
        if values and all(isinstance(v, (int, float)) for v in values):
            out[key] = _mean(values)
    return out


def _build_group(label: str, runs: list[RunRecord]) -> GroupReport:
    """The table of one env config: its baselines and optimum once, its agents seeds pooled."""
    first = runs[0]
    plant = first.plant
    metric_keys = [m[0] for m in report_metrics(plant)]
    agent_names = {r.algo for r in runs}
    baselines = [n for n in first.results["policies"] if n not in agent_names and n != "optimal"]
    notes: list[str] = []
    rows = _reference_rows(runs, baselines, metric_keys, notes)
    agent_rows, curves = _agent_rows(runs, baselines, metric_keys, notes)
    rows += agent_rows

    def order(row: Row) -> tuple[float, float]:
        return (-(row.score if row.score is not None else -math.inf), -row.return_mean)

    rows.sort(key=order)
    periodic = first.results.get("periodic_eval") or {}
    lines = {k: float(v) for k, v in (periodic.get("references") or {}).items() if v is not None}
    return GroupReport(
        label=label,
        env=first.env,
        plant=plant,
        action_mode=(first.results.get("env_params") or {}).get("action_mode"),
        reference=str(first.results["reference"]),
        episodes=len(first.agent["returns"]),
        eval_seed=(first.results.get("eval") or {}).get("seed"),
        rows=rows,
        baselines=baselines,
        curves=curves,
        lines=lines,
        periodic_episodes=periodic.get("episodes"),
        notes=notes,
    )


def _reference_rows(
    runs: list[RunRecord], baselines: list[str], metric_keys: list[str], notes: list[str]
) -> list[Row]:
    """The baselines' and the optimum's rows: from the first run, checked against the others.

    A baseline whose returns differ between the runs adds a note to ``notes`` (so does an optimum
    that is a bound, not the plant's optimum).
    """
    first = runs[0]
    rows: list[Row] = []
    for name in [*baselines, "optimal"]:
        if name not in first.results["policies"]:
            continue
        entry = first.results["policies"][name]
        reference_returns = np.asarray(entry["returns"], dtype=np.float64)
        drift = 0.0
        for run in runs[1:]:
            other = run.results["policies"].get(name)
            if other is not None and len(other["returns"]) == len(reference_returns):
                drift = max(
                    drift, float(np.max(np.abs(np.asarray(other["returns"]) - reference_returns)))
                )
        if drift > 1e-6:
            notes.append(
                f"`{name}` differs between runs of this env config (largest return difference "
                f"{drift:.3g}): its row is the run {first.path.name}; each agent is compared with "
                f"the `{name}` of its own run."
            )
        score = entry.get("score")
        kind = "optimum" if name == "optimal" else "baseline"
        if name == "optimal" and first.results.get("optimal_is_exact") is False:
            # Not the optimum of the plant but a bound: the kind says which ("oracle: reads ...").
            label = str(first.results.get("optimal_label") or "optimal (oracle)")
            kind = label.removeprefix("optimal").strip(" ()") or "oracle"
            if first.results.get("optimal_note"):
                notes.append(str(first.results["optimal_note"]))
        rows.append(
            Row(
                policy=name,
                kind=kind,
                seeds=None,
                score=score,
                score_ci=None,
                score_iqm=score,
                return_mean=float(entry["return_mean"]),
                metrics=_metric_means([entry], metric_keys),
            )
        )
    return rows


def _agent_rows(
    runs: list[RunRecord], baselines: list[str], metric_keys: list[str], notes: list[str]
) -> tuple[list[Row], dict[str, dict[str, list[float]]]]:
    """The learning agents' rows (one per algorithm and hyperparameter variant, seeds pooled)
    and their learning curves; what makes a row's interval weak adds a note to ``notes``."""
    labels = _variant_labels(runs)
    note = _observation_note(runs, labels)
    if note is not None:
        notes.append(note)
    rows: list[Row] = []
    curves: dict[str, dict[str, list[float]]] = {}
    for variant in sorted(set(labels)):
        mine = [r for r, lab in zip(runs, labels, strict=True) if lab == variant]
        seeds = [r.seed for r in mine]
        if len(set(map(str, seeds))) < len(seeds):
            notes.append(
                f"{variant}: {len(seeds)} runs but only {len(set(map(str, seeds)))} distinct seeds "
                "(folders from several sweeps?): every run counts as one sample."
            )
        if len(set(map(str, seeds))) < 3:
            notes.append(
                f"{variant}: {len(set(map(str, seeds)))} seed(s) only: an interval over fewer "
                "than 3 seeds means little (train more, e.g. seed=0,1,2,3,4)."
            )
        rows.append(_agent_row(variant, mine, baselines, metric_keys))
        curve = _curve(mine)
        if curve is not None:
            curves[variant] = curve
    return rows, curves


def _agent_row(
    variant: str, mine: list[RunRecord], baselines: list[str], metric_keys: list[str]
) -> Row:
    """The row of one agent variant over its runs ``mine``: scores, returns, paired wins."""
    entries = [r.agent for r in mine]
    scores = [e.get("score") for e in entries]
    have_scores = all(isinstance(s, (int, float)) for s in scores)
    walls = [(r.results.get("train") or {}).get("wall_s") for r in mine]
    row = Row(
        policy=variant,
        kind="agent",
        seeds=len(mine),
        score=_mean(scores) if have_scores else None,
        score_ci=_ci(scores) if have_scores else None,
        score_iqm=interquartile_mean(scores) if have_scores else None,
        return_mean=_mean([e["return_mean"] for e in entries]),
        metrics=_metric_means(entries, metric_keys),
        wall_s=_mean(walls) if all(isinstance(w, (int, float)) for w in walls) else None,
        algo=mine[0].algo,
        runs=mine,
    )
    for name in baselines:
        pairs = [
            (
                np.asarray(r.agent["returns"], float),
                np.asarray(r.results["policies"][name]["returns"], float),
            )
            for r in mine
            if name in r.results["policies"]
        ]
        if pairs:
            row.wins[name] = _wins(pairs)
    return row


def build_report(
    runs: Sequence[RunRecord], skipped: Sequence[Skipped] = (), sources: Sequence[str] = ()
) -> Report:
    """Group ``runs`` by env config and compute every table row.

    Args:
        runs: usable runs (see :func:`find_runs`).
        skipped: folders that were skipped, listed in the report.
        sources: the paths the runs came from, named in the report's header.
    """
    runs, duplicates = _drop_duplicates(runs)
    skipped = [*skipped, *duplicates]
    groups: dict[str, list[RunRecord]] = {}
    for run in sorted(runs, key=lambda r: str(r.path)):
        groups.setdefault(_group_key(run), []).append(run)
    labels = _group_labels(groups)
    built = [_build_group(labels[k], v) for k, v in groups.items()]
    built.sort(key=lambda g: (g.plant.get("order", 100), g.env, g.label))
    return Report(groups=built, runs=list(runs), skipped=list(skipped), sources=list(sources))


#: config keys that do not change what a run computes (where it logs, how fast, how it resumed).
_NOT_IDENTITY = ("resume", "progress", "threads", "device", "logger", "checkpoint_interval")


def _identity(run: RunRecord) -> str:
    """What makes two runs one: plant and its parameters, algorithm and config, seed, budget."""
    config = {k: v for k, v in (run.config or {}).items() if k not in _NOT_IDENTITY}
    key = {
        "env": run.env,
        "env_params": run.results.get("env_params"),
        "eval": run.results.get("eval"),
        "algo": run.algo,
        "config": config,
        "frames": (run.results.get("train") or {}).get("frames"),
        "seed": run.seed,
    }
    return json.dumps(key, sort_keys=True, default=str)


def _drop_duplicates(runs: Sequence[RunRecord]) -> tuple[list[RunRecord], list[Skipped]]:
    """Each (plant, algorithm, config, seed) once: a copied or resumed copy of a run is no seed.

    Three copies of one seed-3 run would otherwise be "3 seeds" with a zero-width interval.
    The first run (by folder) is kept; the others are listed as skipped, naming it.
    """
    kept: dict[str, RunRecord] = {}
    dropped: list[Skipped] = []
    for run in sorted(runs, key=lambda r: str(r.path)):
        first = kept.setdefault(_identity(run), run)
        if first is not run:
            dropped.append(
                Skipped(
                    run.path,
                    f"a duplicate of {first.path} (same env, algo, config and seed {run.seed}): "
                    "counted once",
                )
            )
    return list(kept.values()), dropped


def load_report(paths: Sequence[str | Path]) -> Report:
    """Find, read and summarise the runs below ``paths``.

    Raises:
        ReportError: no usable run below ``paths`` (the message says what was found instead).
    """
    runs, skipped = find_runs(paths)
    if not runs:
        where = ", ".join(map(str, paths))
        if skipped:
            example = f"{skipped[0].path.name}: {skipped[0].reason}"
            raise ReportError(
                f"no finished run under {where}: {len(skipped)} run folder(s) skipped "
                f"(e.g. {example})"
            )
        raise ReportError(
            f"no runs under {where}: no results.json below it "
            "(make some with `python -m rl4eng.train -m env=... algo=... seed=0,1,2`)"
        )
    return build_report(runs, skipped, [str(p) for p in paths])
