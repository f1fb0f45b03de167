"""``python -m rl4eng.report PATH [PATH ...]``: one report across the seeds of a sweep.

Reads every ``results.json`` below the given folders (a Hydra multirun folder, several, or a glob
of run folders), skips the runs that failed or did not finish (saying which, and why), and writes
``report.md``, ``report.csv`` and two plots (``learning_curves.png``: score and gap to the optimum
during training; ``gap_bars.png``: each policy's gap to the optimum) into the first folder (or
``--out``)::

    python -m rl4eng.train -m env=battery,tank algo=dqn,ppo seed=0,1,2,3,4
    python -m rl4eng.report outputs/multirun/2026-01-01_12-00-00
    python -m rl4eng.report 'outputs/multirun/*/*_tank_*' --out outputs/tank_report

One table per env config: the learning agents (one row per algorithm, its seeds pooled), every
baseline and the exact optimum. Runs are grouped by env config (the env's parameters, so the tank
on discrete flow rates is its own group, compared with the optimum of those rates, and the
evaluation set): baselines and optimum do not depend on the training seed, so they count once per
env config, while each agent is paired with the baselines of its own run.

Statistics (all 95% percentile bootstraps with a fixed seed, :mod:`rl4eng.stats`):

* score interval: across seeds (one score per seed, the seed is the unit that is resampled);
* P(agent > baseline): over the pooled (seed, evaluation start) pairs of the agent's and the
  baseline's per-episode returns (same index = same start), ties counting one half.
"""

from __future__ import annotations

import argparse
import csv
import glob
import io
import json
import math
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rl4eng.errors import ConfigError
from rl4eng.io import atomic_write, refuse_link
from rl4eng.stats import bootstrap_ci, interquartile_mean, score, win_outcomes

__all__ = [
    "GroupReport",
    "Report",
    "ReportError",
    "Row",
    "RunRecord",
    "Skipped",
    "build_report",
    "find_runs",
    "load_report",
    "main",
    "write_report",
]

RESULTS = "results.json"
FAILED = "failed.json"


class ReportError(ValueError):
    """Nothing to report (no runs, a path that does not exist); the message names the fix."""


# ---------------------------------------------------------------------------------- reading runs
@dataclass
class RunRecord:
    """One finished run: its folder, its ``results.json`` and (when present) its ``config.yaml``."""

    path: Path
    results: dict[str, Any]
    config: dict[str, Any] | None = None

    @property
    def env(self) -> str:
        return str(self.results["env"])

    @property
    def algo(self) -> str:
        return str(self.results["algo"])

    @property
    def seed(self) -> Any:
        return self.results.get("seed")

    @property
    def agent(self) -> dict[str, Any]:
        return self.results["policies"][self.algo]

    @property
    def plant(self) -> dict[str, Any]:
        """The plant's declaration this run's ``results.json`` carries (see :func:`declaration`)."""
        return declaration(self.results)


def declaration(results: dict[str, Any]) -> dict[str, Any]:
    """The plant declaration of a ``results.json`` (``Plant.describe()``): title, reference,
    metrics. A file written before results carried it gets the registered plant's (this imports
    the plants, and torch), or a bare one for a plant not registered here."""
    plant = results.get("plant")
    if isinstance(plant, dict) and isinstance(plant.get("metrics"), list):
        return plant
    name = str(results.get("env"))
    try:
        from rl4eng.plants import get_plant

        return get_plant(name).describe()
    except ValueError:
        reference = results.get("reference")
        return {
            "name": name,
            "title": name,
            "reference": reference,
            "reference_text": f"`{reference}`",
            "metrics": [],
            "report_note": None,
            "order": 100,
        }


def _report_metrics(plant: dict[str, Any]) -> list[tuple[str, str, str]]:
    """The (key, header, format) of the metrics a plant shows in the report's tables."""
    return [(m["key"], m["header"], m["fmt"]) for m in plant["metrics"] if m.get("report")]


@dataclass
class Skipped:
    """A run folder the report could not use, and why."""

    path: Path
    reason: str


def _expand(paths: Sequence[str | Path]) -> list[Path]:
    """The paths given, with globs the shell did not expand (quoted ones) expanded here."""
    out: list[Path] = []
    for text in map(str, paths):
        if Path(text).exists():
            out.append(Path(text))
            continue
        matches = sorted(glob.glob(text)) if any(c in text for c in "*?[") else []
        if not matches:
            raise ReportError(
                f"{text} does not exist: give a multirun folder (outputs/multirun/<date>_<time>), "
                "run folders, or a glob of them"
            )
        out.extend(Path(m) for m in matches)
    return out


def _run_folders(path: Path) -> list[Path]:
    """Run folders at or below ``path``: those with a results.json, a failed.json or a .hydra/."""
    if path.is_file():
        return [path.parent] if path.name in (RESULTS, FAILED) else []
    found = []
    for root, dirs, files in os.walk(path):
        # .hydra/ and .submitit/ hold Hydra's and submitit's own files, never a run.
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        if RESULTS in files or FAILED in files or os.path.isdir(os.path.join(root, ".hydra")):
            found.append(Path(root))
    return found


def _first_line(text: Any) -> str:
    lines = str(text).strip().splitlines()
    return lines[0] if lines else ""


def _check_results(data: Any) -> str | None:
    """Why ``data`` is not a usable results.json (``None`` when it is)."""
    if not isinstance(data, dict):
        return "not a JSON object"
    for key in ("env", "policies", "reference"):
        if key not in data:
            return f"no '{key}'"
    algo = data.get("algo")
    if algo is None:
        return "no learning agent in it (an `rl4eng.evaluate` run)"
    policies = data["policies"]
    if not isinstance(policies, dict) or algo not in policies:
        return f"no results of its agent '{algo}' under 'policies'"
    lengths = set()
    for name, entry in policies.items():
        if not isinstance(entry, dict) or not isinstance(entry.get("returns"), list):
            return f"no per-episode 'returns' of '{name}'"
        if "return_mean" not in entry:
            return f"no 'return_mean' of '{name}'"
        bad = _not_finite([entry["return_mean"], *entry["returns"]])
        if bad is not None:
            return f"'{name}' has a return of {bad} (every return must be a finite number)"
        lengths.add(len(entry["returns"]))
    if len(lengths) != 1 or 0 in lengths:
        return "the policies' 'returns' lists differ in length (they must share the starts)"
    return None


def _not_finite(values: Sequence[Any]) -> str | None:
    """The first value that is not a finite number, as JSON shows it (``None``: all are)."""
    for value in values:
        number = isinstance(value, (int, float)) and not isinstance(value, bool)
        if not number or not math.isfinite(value):
            return json.dumps(value)
    return None


def _read_config(folder: Path) -> dict[str, Any] | None:
    path = folder / "config.yaml"
    if not path.is_file():
        return None
    try:
        import yaml

        config = yaml.safe_load(path.read_text())
    except Exception:  # a damaged config only costs the hyperparameter labels
        return None
    return config if isinstance(config, dict) else None


def read_run(folder: Path) -> RunRecord | Skipped:
    """The run in ``folder``, or why it cannot be used."""
    failed = folder / FAILED
    if failed.exists():
        try:
            error = json.loads(failed.read_text()).get("error") or "no error message"
        except (OSError, ValueError, AttributeError):
            error = "failed.json is unreadable"
        return Skipped(folder, f"failed: {_first_line(error)}")
    path = folder / RESULTS
    if not path.exists():
        return Skipped(
            folder, "no results.json: the run did not finish (running, killed, timed out)"
        )
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        return Skipped(folder, f"unreadable results.json: {_first_line(exc)}")
    problem = _check_results(data)
    if problem is not None:
        return Skipped(folder, f"unusable results.json: {problem}")
    return RunRecord(folder, data, _read_config(folder))


def find_runs(paths: Sequence[str | Path]) -> tuple[list[RunRecord], list[Skipped]]:
    """Every run folder at or below ``paths``: the usable runs and the skipped folders.

    Args:
        paths: multirun folders, run folders, ``results.json`` files or globs of them.

    Returns:
        ``(runs, skipped)``, each sorted by folder.

    Raises:
        ReportError: a path that does not exist (or a glob that matches nothing).
    """
    seen: dict[Path, None] = {}
    for path in _expand(paths):
        for folder in _run_folders(path):
            seen.setdefault(folder.resolve(), None)
    runs: list[RunRecord] = []
    skipped: list[Skipped] = []
    for folder in sorted(seen):
        record = read_run(folder)
        (runs if isinstance(record, RunRecord) else skipped).append(record)
    return runs, skipped


# ---------------------------------------------------------------------------------- statistics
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
    first = runs[0]
    env = first.env
    plant = first.plant
    metric_keys = [m[0] for m in _report_metrics(plant)]
    agent_names = {r.algo for r in runs}
    reference = str(first.results["reference"])
    baselines = [n for n in first.results["policies"] if n not in agent_names and n != "optimal"]
    notes: list[str] = []

    # Baselines and optimum: once per env config (from the first run), checked against the others.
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

    # Learning agents: one row per algorithm (and hyperparameter variant), seeds pooled.
    labels = _variant_labels(runs)
    note = _observation_note(runs, labels)
    if note is not None:
        notes.append(note)
    curves: dict[str, dict[str, list[float]]] = {}
    for variant in sorted(set(labels)):
        mine = [r for r, lab in zip(runs, labels, strict=True) if lab == variant]
        entries = [r.agent for r in mine]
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
        rows.append(row)
        curve = _curve(mine)
        if curve is not None:
            curves[variant] = curve

    def order(row: Row) -> tuple[float, float]:
        return (-(row.score if row.score is not None else -math.inf), -row.return_mean)

    rows.sort(key=order)
    periodic = first.results.get("periodic_eval") or {}
    lines = {k: float(v) for k, v in (periodic.get("references") or {}).items() if v is not None}
    return GroupReport(
        label=label,
        env=env,
        plant=plant,
        action_mode=(first.results.get("env_params") or {}).get("action_mode"),
        reference=reference,
        episodes=len(first.agent["returns"]),
        eval_seed=(first.results.get("eval") or {}).get("seed"),
        rows=rows,
        baselines=baselines,
        curves=curves,
        lines=lines,
        periodic_episodes=periodic.get("episodes"),
        notes=notes,
    )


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


# ---------------------------------------------------------------------------------- writing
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
    metrics = _report_metrics(group.plant)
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
    metric_keys = list(dict.fromkeys(m[0] for g in report.groups for m in _report_metrics(g.plant)))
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


# ---------------------------------------------------------------------------------- command line
def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m rl4eng.report``; returns the exit status."""
    parser = argparse.ArgumentParser(
        prog="python -m rl4eng.report",
        description="One report across the seeds of a sweep: tables per env config (score with "
        "its bootstrap interval across seeds, paired win probabilities against every baseline), "
        "learning curves in score and bars of the gap to the optimum.",
    )
    parser.add_argument(
        "paths",
        nargs="+",
        metavar="PATH",
        help="a multirun folder (outputs/multirun/<date>_<time>), several, or run folders (globs "
        "are expanded)",
    )
    parser.add_argument(
        "--out", type=Path, help="folder of report.md/report.csv/PNGs (default: the first PATH)"
    )
    parser.add_argument("--no-plots", action="store_true", help="write no PNGs (faster)")
    parser.add_argument("--quiet", action="store_true", help="print no tables")
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    from rl4eng.outpaths import output_dir_problem

    if args.out is not None and (problem := output_dir_problem(args.out)) is not None:
        print(f"rl4eng: error: {problem}", file=sys.stderr)
        return 2
    try:
        report = load_report(args.paths)
    except ReportError as exc:
        print(f"rl4eng: error: {exc}", file=sys.stderr)
        return 2
    out_dir = args.out if args.out is not None else _default_out(args.paths)
    if args.out is None and (problem := output_dir_problem(out_dir, "the report's folder")):
        print(f"rl4eng: error: {problem} (give --out a writable folder)", file=sys.stderr)
        return 2
    try:
        written = write_report(report, out_dir, plots=not args.no_plots)
    except ConfigError as exc:  # a planted symbolic link at one of the report's files
        print(f"rl4eng: error: {exc}", file=sys.stderr)
        return 2
    for skip in report.skipped:
        print(f"skipped {skip.path}: {skip.reason}")
    if not args.quiet:
        for group in report.groups:
            print(f"\n{group.label}\n{group_table(group)}", end="")
    print(
        f"\n{len(report.runs)} runs in {len(report.groups)} env config(s), "
        f"{len(report.skipped)} skipped; wrote {', '.join(str(p) for p in written)}"
    )
    return 0


def _default_out(paths: Sequence[str]) -> Path:
    """The first PATH (its folder for a file, its first match for a glob), as ``--help`` says.

    Never a folder above the paths: two runs on other disks once put the report into ``/``.
    """
    first = _expand(paths[:1])[0]
    return first.parent if first.is_file() else first


if __name__ == "__main__":
    sys.exit(main())
