"""``python -m rl4eng.bench conditions``: train on a distribution of tanks, judge on held-out ones.

Trains ``env=tank_varying`` with every algorithm of ``--algos`` (default ppo and dqn, each with
its defaults from ``conf/env_algo/tank_varying_<algo>.yaml``) on ``--seeds`` seeds in one Hydra
multirun (an algorithm's seeds in one process, ``seeds=[...]``; ``--separate-processes`` for one
process per seed), then judges every saved agent on the condition grid (``python -m rl4eng.evaluate
checkpoint=RUN conditions=tank_grid``, ``--jobs`` at a time), and writes ``conditions.md``: per
algorithm, the condition-by-policy table of the mean score over seeds (worst condition at the
bottom) and the targets of the issue with PASS/FAIL::

    python -m rl4eng.bench conditions                       # 10 runs, then 10 grid evaluations
    python -m rl4eng.bench conditions --separate-processes  # the same, one process per seed
    python -m rl4eng.bench conditions --algos ppo --seeds 3 --out outputs/bench/conditions/x
    python -m rl4eng.bench conditions --tiny --seeds 2      # smoke test of the whole path

Nothing is chosen here: the defaults were chosen on the training distribution (periodic
evaluation), never on this grid. The targets (PPO, mean over seeds):

* noise-free conditions inside the training ranges: mean score >= 0.98, worst >= 0.95, and
  P(ppo > pid_tuned) > 0.5 on each;
* outlet coefficient 0.4 or 0.6 (the plant differs from the MPC's nominal model): P(ppo > mpc)
  > 0.5 on each;
* measurement noise: P(ppo > pid_tuned) > 0.5 and P(ppo > mpc) > 0.5 on each;
* outside the training ranges (area 2), the setpoint step (whose optimum knows the step in
  advance, so that no controller of the current setpoint comes near 1) and the inflow
  disturbance: reported.

Run from a checkout, it writes ``conditions.md``'s tables and seed 0's figure into
``docs/results/conditions.md`` and ``docs/img/`` (between the markers :mod:`rl4eng.bench.docs`
describes); ``--docs DIR`` names another docs folder, ``--no-docs`` writes none, ``--tiny`` none
unless ``--docs`` is given, and ``--from OUT_DIR`` re-renders them from a finished run.

Exit status: 0 when every target passes (always with ``--tiny``), 1 when one fails, 2 when the
runs could not be made.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from rl4eng.bench import docs
from rl4eng.bench.quality import _cores, _joblib_installed, _quote
from rl4eng.io import atomic_write, open_no_follow
from rl4eng.run.checkpoint import is_seeds_folder

__all__ = ["TargetResult", "aggregate", "check_targets", "main"]

#: the page of the docs folder the tables and the figure go to.
PAGE = "results/conditions.md"

#: the overrides of ``--tiny``: budgets that finish in seconds per run.
TINY_TRAIN = (
    "algo.total_frames=4096",
    "algo.eval_interval=2048",
    "eval.episodes=20",
    "periodic_eval_episodes=10",
    "eval.plots=false",
)
TINY_EVAL = ("eval.episodes=20", "eval.plots=false")


# ---------------------------------------------------------------------------------- aggregating
def aggregate(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One algorithm's grid results over seeds: per condition, the mean of each policy's score.

    Args:
        runs: the ``results.json`` of ``rl4eng.evaluate ... conditions=...`` for each seed.

    Returns:
        ``{"agent", "seeds", "compared", "conditions": {name: {"params", "env_params",
        "optimal_label", "scores": {policy: mean}, "p_beats": {baseline: mean}, "seed_scores":
        [...]}}}``.
    """
    first = runs[0]
    agent = first["agent"]
    out: dict[str, Any] = {"agent": agent, "seeds": [r["seed"] for r in runs]}
    out["compared"] = list(first["compared"])
    out["train_env_params"] = first["train_env_params"]
    conditions: dict[str, Any] = {}
    for name, entry in first["conditions"].items():
        per_seed = [r["conditions"][name]["policies"] for r in runs]
        scores = {
            policy: float(np.mean([p[policy]["score"] for p in per_seed]))
            for policy in entry["policies"]
            if all(p.get(policy, {}).get("score") is not None for p in per_seed)
        }
        p_beats = {
            other: float(np.mean([p[agent]["p_beats"][other] for p in per_seed]))
            for other in entry["policies"][agent]["p_beats"]
        }
        conditions[name] = {
            "params": entry["params"],
            "env_params": entry["env_params"],
            "optimal_label": entry["optimal_label"],
            "scores": scores,
            "p_beats": p_beats,
            "seed_scores": [p[agent]["score"] for p in per_seed],
        }
    out["conditions"] = conditions
    return out


def table(summary: dict[str, Any]) -> str:
    """Markdown: condition by policy (mean score over seeds), worst condition of the agent last."""
    agent, compared = summary["agent"], summary["compared"]
    others = [c for c in compared if c != agent]
    n = len(summary["seeds"])
    header = ["condition", f"`{agent}` ({n} seeds)", *[f"`{c}`" for c in others]]
    header += [f"P(`{agent}` > `{c}`)" for c in others] + ["1 = (score against)"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    rows = sorted(
        summary["conditions"].items(), key=lambda item: item[1]["scores"][agent], reverse=True
    )
    for name, entry in rows:
        row = [name] + [f"{entry['scores'].get(c, math.nan):.3f}" for c in compared]
        row += [f"{entry['p_beats'].get(c, math.nan):.2f}" for c in others]
        row.append(f"`{entry['optimal_label']}`")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------- the targets
def _inside_training_ranges(env_params: dict[str, Any], train: dict[str, Any]) -> bool:
    for key, bounds in train.items():
        if key.endswith("_range") and bounds is not None:
            value = env_params.get(key.removesuffix("_range"))
            if value is not None and not bounds[0] <= value <= bounds[1]:
                return False
    return True


def _noise_free(env_params: dict[str, Any]) -> bool:
    return not env_params.get("measurement_noise_std") and not env_params.get(
        "inflow_disturbance_std"
    )


def _steps(env_params: dict[str, Any]) -> bool:
    return bool(env_params.get("setpoint_steps"))


class TargetResult(dict):
    """One target: ``target``, ``measured`` (text), ``passed`` (``None``: reported only)."""


def check_targets(summary: dict[str, Any]) -> list[TargetResult]:
    """The issue's targets of one algorithm's grid summary (see the module docstring)."""
    agent, conditions = summary["agent"], summary["conditions"]
    train = summary["train_env_params"]
    results: list[TargetResult] = []

    def row(target: str, measured: str, passed: bool | None) -> None:
        results.append(TargetResult(target=target, measured=measured, passed=passed))

    # The noise-free plants of constant setpoint: on a setpoint step the optimum knows the
    # schedule in advance (a preview no controller of the current setpoint has: the MPC scores
    # about 0.66 there), so the step is reported on its own below.
    clean = {
        n: c
        for n, c in conditions.items()
        if _noise_free(c["env_params"])
        and not _steps(c["env_params"])
        and _inside_training_ranges(c["env_params"], train)
    }
    if clean:
        scores = {n: c["scores"][agent] for n, c in clean.items()}
        mean, worst = float(np.mean(list(scores.values()))), min(scores, key=scores.get)
        row(
            f"noise-free, inside the training ranges ({len(clean)}): mean score >= 0.98",
            f"{mean:.3f}",
            mean >= 0.98,
        )
        row("... worst condition >= 0.95", f"{scores[worst]:.3f} ({worst})", scores[worst] >= 0.95)
        lost = {n: c["p_beats"].get("pid_tuned", math.nan) for n, c in clean.items()}
        bad = [f"{n}: {p:.2f}" for n, p in lost.items() if not p > 0.5]
        row(
            "... P(> `pid_tuned`) > 0.5 on each",
            "all" if not bad else f"{len(lost) - len(bad)}/{len(lost)}; not: " + ", ".join(bad),
            not bad,
        )
    wrong_model = {
        n: c
        for n, c in conditions.items()
        if c["env_params"].get("outlet_coefficient") not in (None, 0.5)
    }
    if wrong_model:
        beats = {n: c["p_beats"].get("mpc", math.nan) for n, c in wrong_model.items()}
        bad = [f"{n}: {p:.2f}" for n, p in beats.items() if not p > 0.5]
        row(
            f"outlet 0.4 or 0.6 ({len(beats)}): P(> `mpc`) > 0.5 on each",
            "all" if not bad else f"{len(beats) - len(bad)}/{len(beats)}; not: " + ", ".join(bad),
            not bad,
        )
    noisy = {n: c for n, c in conditions.items() if c["env_params"].get("measurement_noise_std")}
    for baseline in ("pid_tuned", "mpc"):
        if not noisy:
            break
        beats = {n: c["p_beats"].get(baseline, math.nan) for n, c in noisy.items()}
        bad = [f"{n}: {p:.2f}" for n, p in beats.items() if not p > 0.5]
        row(
            f"measurement noise ({len(beats)}): P(> `{baseline}`) > 0.5 on each",
            "all" if not bad else f"{len(beats) - len(bad)}/{len(beats)}; not: " + ", ".join(bad),
            not bad,
        )

    def report(what: str, selected: dict[str, Any]) -> None:
        for name, c in selected.items():
            scores = c["scores"]
            text = ", ".join(f"{p} {scores[p]:.3f}" for p in summary["compared"] if p in scores)
            row(f"{what}: {name} (reported)", text, None)

    report(
        "outside the training ranges",
        {
            n: c
            for n, c in conditions.items()
            if not _inside_training_ranges(c["env_params"], train)
        },
    )
    report(
        "a setpoint step (the optimum previews it)",
        {n: c for n, c in conditions.items() if _steps(c["env_params"])},
    )
    report(
        "an inflow disturbance",
        {
            n: c
            for n, c in conditions.items()
            if c["env_params"].get("inflow_disturbance_std")
            and not c["env_params"].get("measurement_noise_std")
        },
    )
    return results


def targets_table(algo: str, results: Sequence[TargetResult]) -> str:
    lines = ["| algo | target | measured (mean over seeds) | result |", "|---|---|---|---|"]
    for r in results:
        verdict = "reported" if r["passed"] is None else ("**PASS**" if r["passed"] else "**FAIL**")
        lines.append(f"| {algo} | {r['target']} | {r['measured']} | {verdict} |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------- the command
def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m rl4eng.bench conditions",
        description="Train env=tank_varying over seeds, judge every agent on a condition grid, "
        "and check the targets.",
    )
    parser.add_argument("--seeds", type=int, default=5, help="seeds 0..N-1 (default 5)")
    parser.add_argument("--algos", nargs="+", default=["ppo", "dqn"], help="default: ppo dqn")
    parser.add_argument("--conditions", default="tank_grid", help="the conditions set")
    parser.add_argument("--out", type=Path, help="default outputs/bench/conditions/<date>_<time>")
    parser.add_argument("--jobs", type=int, help="parallel runs (default: every core)")
    parser.add_argument("--tiny", action="store_true", help="tiny budgets: a smoke test")
    parser.add_argument(
        "--separate-processes",
        action="store_true",
        help="one process per seed (default: an algorithm's seeds in one process, seeds=[...])",
    )
    parser.add_argument(
        "--skip-training",
        action="store_true",
        help="judge the agents already trained under --out/train (no new training; agents "
        "judged already keep their results)",
    )
    docs.add_arguments(parser, "conditions", PAGE)
    return parser


def train_command(out: Path, args, jobs: int) -> list[str]:
    """The ``python -m rl4eng.train -m ...`` command that trains the bench's agents."""
    seeds = ",".join(str(s) for s in range(args.seeds))
    # One thread per process where a process runs per seed; an algorithm's seeds in one process
    # share the cores its fewer processes leave free.
    threads = 1 if args.separate_processes else max(1, jobs // min(jobs, len(args.algos)))
    cmd = [
        sys.executable,
        "-m",
        "rl4eng.train",
        "-m",
        "env=tank_varying",
        f"algo={','.join(args.algos)}",
        f"seed={seeds}" if args.separate_processes else f"seeds=[{seeds}]",
        "progress=false",
        f"threads={threads}",
        f"hydra.sweep.dir={_quote(str((out / 'train').resolve()))}",
    ]
    if _joblib_installed():
        cmd += ["hydra/launcher=joblib", f"hydra.launcher.n_jobs={jobs}"]
    if args.tiny:
        cmd += list(TINY_TRAIN)
    return cmd


def _train(out: Path, args, jobs: int) -> int:
    cmd = train_command(out, args, jobs)
    print("$ python " + " ".join(cmd[1:]), flush=True)
    with open_no_follow(out / "train.log", "w") as log:
        return subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, check=False).returncode


def _judge(run: Path, args, threads: int = 1) -> tuple[Path, int, float]:
    """Judge ``run`` on the grid (a seeds job: each of its seeds, in one process, the baselines'
    part of the grid made once); the grid's folder, the exit status and the wall seconds."""
    dest = run / args.conditions
    seeds = trained_runs_of(run) if is_seeds_folder(run) else []
    done = [grid_folder(r, args.conditions) / "results.json" for r in seeds] or [
        dest / "results.json"
    ]
    if args.skip_training and all(p.is_file() for p in done):
        return dest, 0, 0.0  # judged already
    cmd = [
        sys.executable,
        "-m",
        "rl4eng.evaluate",
        # checkpoint= is read before Hydra parses the command line: a plain path, not quoted.
        f"checkpoint={run.resolve()}",
        f"conditions={args.conditions}",
        f"threads={threads}",
        f"hydra.run.dir={_quote(str(dest.resolve()))}",
    ]
    if args.tiny:
        cmd += list(TINY_EVAL)
    began = time.perf_counter()
    with open_no_follow(run / f"{args.conditions}.log", "w") as log:
        code = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, check=False).returncode
    return dest, code, time.perf_counter() - began


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m rl4eng.bench conditions``; returns the exit status."""
    parser = _parser()
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    if args.seeds < 1:
        parser.error(f"--seeds={args.seeds} is invalid: it must be >= 1")
    docs_dir = docs.docs_dir(args, PAGE, smoke=args.tiny)
    try:  # the page is checked before any work, not after the training
        if docs_dir is not None:
            docs.check_pages({docs_dir / PAGE: [("conditions", None)]})
        if args.from_dir is not None:
            if docs_dir is None:
                raise docs.DocsError(
                    f"--from renders the docs, but none are to be written: give --docs DIR (or "
                    f"run from the project's folder, which holds docs/{PAGE})"
                )
            text, _ = summarise(args.from_dir, args.conditions)
            written = render_docs(args.from_dir, args.conditions, text, docs_dir)
            print(f"docs: wrote {', '.join(str(p) for p in written)} from {args.from_dir}")
            return 0
    except docs.DocsError as exc:
        print(f"rl4eng: error: {exc}", file=sys.stderr)
        return 2
    jobs = args.jobs or _cores()
    out = args.out or Path("outputs/bench/conditions") / datetime.now().strftime(
        "%Y-%m-%d_%H-%M-%S"
    )
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, RL_WARNINGS="False")
    os.environ.update(env)
    began = time.perf_counter()
    if not args.skip_training:
        code = _train(out, args, jobs)
        print(f"training: {time.perf_counter() - began:.1f} s, exit status {code}")
    runs = trained_runs(out)
    units = list(dict.fromkeys(_unit(run) for run in runs))  # a seeds job is judged as one
    if not runs:
        print(
            f"rl4eng: error: no finished run under {out / 'train'} (see {out / 'train.log'})",
            file=sys.stderr,
        )
        return 2
    began = time.perf_counter()
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        threads = max(1, jobs // max(1, len(units)))  # fewer judges than cores: threads each
        judged = dict(
            zip(units, pool.map(lambda unit: _judge(unit, args, threads), units), strict=True)
        )
    print(f"grid evaluations: {len(runs)} in {time.perf_counter() - began:.1f} s")
    for run in runs:
        unit = _unit(run)
        if (
            judged[unit][1] != 0
            or not (grid_folder(run, args.conditions) / "results.json").is_file()
        ):
            print(
                f"skipped {run.name}: the grid evaluation failed (see {unit}/{args.conditions}.log)"
            )
    try:
        report, all_pass = summarise(out, args.conditions)
    except docs.DocsError as exc:  # every grid evaluation failed
        print(f"rl4eng: error: {exc}", file=sys.stderr)
        return 2
    atomic_write(out / "conditions.md", report)
    print(report)
    print(f"wrote {out / 'conditions.md'}")
    if docs_dir is not None:
        try:
            written = render_docs(out, args.conditions, report, docs_dir)
        except docs.DocsError as exc:
            print(f"rl4eng: error: {exc}", file=sys.stderr)
            return 2
        print(f"docs: wrote {', '.join(str(p) for p in written)}")
    else:
        print("docs: not written (--docs DIR writes them)")
    if args.tiny:
        return 0
    return 0 if all_pass else 1


def trained_runs(out: Path) -> list[Path]:
    """The finished training runs under ``out/train``: a multirun's job folders, or for a job
    that trained its seeds in one process (``seeds=[...]``) its ``seed<s>/`` folders."""
    train = out / "train"
    found = [*train.glob("*/results.json"), *train.glob("*/seed*/results.json")]
    return sorted(p.parent for p in found)


def trained_runs_of(job: Path) -> list[Path]:
    """The finished seeds of a job that trained its seeds in one process."""
    return sorted(p.parent for p in job.glob("seed*/results.json"))


def _unit(run: Path) -> Path:
    """What judges ``run``: its seeds job (judged as one), or the run itself."""
    return run.parent if is_seeds_folder(run.parent) else run


def grid_folder(run: Path, conditions: str) -> Path:
    """Where ``run``'s grid evaluation goes: ``RUN/<conditions>/``, or for a seed of a seeds job
    ``JOB/<conditions>/seed<s>/`` (the job's seeds judged in one ``rl4eng.evaluate``)."""
    if is_seeds_folder(run.parent):
        return run.parent / conditions / run.name
    return run / conditions


def _judged(out: Path, conditions: str) -> list[tuple[Path, dict[str, Any]]]:
    """Each trained run with a finished grid evaluation, and that evaluation's results."""
    found = []
    for run in trained_runs(out):
        dest = grid_folder(run, conditions) / "results.json"
        if dest.is_file():
            found.append((run, json.loads(dest.read_text())))
    return found


def summarise(out: Path, conditions: str) -> tuple[str, bool]:
    """``conditions.md`` of a benchmark's folder, and whether PPO's targets pass.

    Raises:
        docs.DocsError: no run of ``out`` has a finished grid evaluation (``--from``).
    """
    by_algo: dict[str, list[dict[str, Any]]] = {}
    wall: dict[str, dict[Any, float]] = {}  # per training job: a run, or a stack of seeds
    judged = _judged(out, conditions)
    if not judged:
        raise docs.DocsError(
            f"no finished grid evaluation under {out / 'train'} (see the runs' "
            f"{conditions}.log; --from names the --out folder of an earlier `python -m "
            "rl4eng.bench conditions`)"
        )
    for run, results in judged:
        trained = json.loads((run / "results.json").read_text())
        by_algo.setdefault(results["algo"], []).append(results)
        together = trained["train"].get("trained_with")
        job = (run.parent, "stack") if together else run
        wall.setdefault(results["algo"], {})[job] = trained["train"]["wall_s"]
    text = [f"# {conditions}: agents trained on env=tank_varying, judged on held-out plants\n"]
    all_pass = True
    for algo, results in by_algo.items():
        results.sort(key=lambda r: r["seed"])
        summary = aggregate(results)
        checks = check_targets(summary)
        all_pass &= all(c["passed"] is not False for c in checks) or algo != "ppo"
        jobs = wall[algo]
        per = "per run" if len(jobs) == len(results) else "per job of seeds trained together"
        text.append(
            f"\n## {algo}: mean score over seeds {summary['seeds']} "
            f"(training {np.mean(list(jobs.values())):.1f} s {per} on average)\n\n"
        )
        text.append(table(summary))
        text.append("\n" + targets_table(algo, checks))
        atomic_write(out / f"{algo}_summary.json", json.dumps(summary, indent=1))
    return "".join(text), all_pass


def render_docs(out: Path, conditions: str, report: str, docs_dir: Path) -> list[Path]:
    """Write ``report`` (``conditions.md``) and seed 0's grid figure into the docs.

    Returns:
        The page and the figure written.

    Raises:
        docs.DocsError: the page or its markers are missing.
    """
    from types import SimpleNamespace

    from rl4eng.report import provenance_lines

    judged = _judged(out, conditions)
    # What made the agents: the training runs' provenance (a grid's results.json records none).
    runs = [
        SimpleNamespace(results=json.loads((run / "results.json").read_text())) for run, _ in judged
    ]
    body = report.split("\n", 1)[1].replace("\n## ", "\n### ")  # under the page's headings
    lines = [
        f"_Generated by `python -m rl4eng.bench conditions` from {len(judged)} judged agents, "
        f"read from the folder `{out.name}`. Re-render with `python -m rl4eng.bench conditions "
        "--from OUT_DIR`._",
        "",
        *(f"_{line}_" for line in provenance_lines(runs)),
        body,
    ]
    figures = {}
    first = next((run for run, r in judged if r["algo"] == "ppo" and r["seed"] == 0), None)
    figure = None if first is None else grid_folder(first, conditions) / "conditions.png"
    if figure is not None and figure.is_file():
        name = f"conditions_{conditions}.png"
        figures[figure] = docs_dir / "img" / name
        lines += [
            "",
            "PPO (seed 0) and the baselines on conditions of the grid, from the same start:",
            "",
            f"![Conditions](../img/{name})",
        ]
    blocks = {docs_dir / PAGE: [("conditions", None, "\n".join(lines))]}
    return docs.write_blocks(blocks, figures)
