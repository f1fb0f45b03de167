"""``python -m rl4eng.bench plants``: the default agents on plants declared from their physics.

For each plant module (by default three of the test plants of a source checkout's ``tests/plants/``:
a heated room, two tanks in cascade and a CSTR), PPO and DQN with their DEFAULT settings (no
``env_algo`` file applies to these plants) over ``--seeds`` seeds. Each run is one whole
``python -m rl4eng.train env=<plant> algo=<algo> seed=<s>`` command in a process of its own
(``RL4ENG_PLUGINS`` names the module), timed from start to exit, imports and baselines included:
the time a user waits. Then ``rl4eng.report`` over the runs, and per (plant, algo) PASS/FAIL
against the target "beats ``pid_tuned``": the mean score above ``pid_tuned``'s, the paired
P(agent > ``pid_tuned``) of the report above 0.5, and the mean whole-command time within
``--budget`` seconds (60). The table shows the training loop's own time beside it (from each
run's ``results.json``): the rest is Python's imports, the baselines (the tuner, the MPC, the
optimum and its refinement check) and the evaluations, and on a shared machine both grow with
its load::

    python -m rl4eng.bench plants                       # 3 plants x 2 algos x 5 seeds
    python -m rl4eng.bench plants --jobs 2 --out outputs/bench/plants/main
    python -m rl4eng.bench plants --tiny --seeds 1      # smoke test: tiny budgets (no docs)
    python -m rl4eng.bench plants --plants-dir my/plants --plants my_plant

Exit status: 0 when every target passes (always with ``--tiny``), 1 when one fails or is
missing, 2 when no run finished.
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

from rl4eng.bench import docs
from rl4eng.io import atomic_write, open_no_follow
from rl4eng.report import (
    Report,
    ReportError,
    group_table,
    load_report,
    provenance_lines,
    write_report,
)

__all__ = ["ALGOS", "DEFAULT_PLANTS", "check_plants", "main", "run_command"]

ALGOS = ("ppo", "dqn")
#: the page of the docs folder the targets table goes to (between its markers).
PAGE = "guide/your-plant.md"
#: the test plants of a source checkout (modules of ``tests/plants/`` named as their plants).
DEFAULT_PLANTS = ("heated_room", "two_tanks", "cstr")
#: the baseline an agent must beat.
RIVAL = "pid_tuned"
#: the overrides of ``--tiny``: budgets that finish in seconds per run.
TINY = (
    "algo.total_frames=2048",
    "algo.eval_interval=1024",
    "eval.episodes=50",
    "periodic_eval_episodes=10",
)


def _default_plants_dir() -> Path:
    return Path(__file__).resolve().parents[2] / "tests" / "plants"


def run_command(
    plant: str, algo: str, seed: int, folder: Path, *, tiny: bool, overrides: Sequence[str]
) -> list[str]:
    """The ``python -m rl4eng.train`` command of one run."""
    cmd = [
        sys.executable,
        "-m",
        "rl4eng.train",
        f"env={plant}",
        f"algo={algo}",
        f"seed={seed}",
        "progress=false",
        f"hydra.run.dir='{folder.resolve()}'",
    ]
    return cmd + (list(TINY) if tiny else []) + list(overrides)


def _run(cmd: list[str], env: dict[str, str], log: Path) -> tuple[int, float]:
    """Run one command to its end; ``(exit status, whole-command seconds)``."""
    start = time.perf_counter()
    with open_no_follow(log, "w") as out:
        rc = subprocess.run(
            cmd, stdout=out, stderr=subprocess.STDOUT, env=env, check=False
        ).returncode
    return rc, time.perf_counter() - start


def _training_seconds(folder: Path) -> float | None:
    """The training loop's wall time of a finished run (its ``results.json``), if it says."""
    try:
        return float(json.loads((folder / "results.json").read_text())["train"]["wall_s"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def check_plants(
    report: Report,
    seconds: dict[tuple[str, str], list[float]],
    budget: float,
    training: dict[tuple[str, str], list[float]] | None = None,
) -> tuple[str, bool]:
    """The PASS/FAIL table: per (plant, algo), the agent against ``pid_tuned`` and the budget.

    Args:
        report: the report over the runs.
        seconds: whole-command seconds of each finished run, per (plant, algo).
        budget: the most seconds a whole command may take (its mean over the seeds).
        training: the training loop's seconds of the same runs (shown, not judged).
    """
    training = training or {}
    header = (
        f"| env | algo | score (mean over seeds) | `{RIVAL}` score | P(> `{RIVAL}`) | "
        "whole command (s, mean / max) | training (s, mean) | seeds | result |"
    )
    lines = [header, "|---|---|---|---|---|---|---|---|---|"]
    all_pass = True
    for (plant, algo), times in seconds.items():
        # DQN trains on the discrete actions: its table (and pid_tuned's row) is the discrete one.
        group = next((g for g in report.groups if g.env == plant and g.agent_rows(algo)), None)
        rows = group.agent_rows(algo) if group is not None else []
        rival = group.row(RIVAL) if group is not None else None
        row = rows[0] if rows else None
        if not times or row is None or rival is None or row.score is None or RIVAL not in row.wins:
            lines.append(f"| {plant} | {algo} | – | – | – | – | – | 0 | **MISSING** |")
            all_pass = False
            continue
        win = row.wins[RIVAL][0]
        mean_s, max_s = sum(times) / len(times), max(times)
        trained = training.get((plant, algo), [])
        train_s = f"{sum(trained) / len(trained):.1f}" if trained else "–"
        ok = row.score > rival.score and win > 0.5 and mean_s <= budget and math.isfinite(win)
        all_pass &= ok
        lines.append(
            f"| {plant} | {algo} | {row.score:.3f} | {rival.score:.3f} | {win:.3f} | "
            f"{mean_s:.1f} / {max_s:.1f} | {train_s} | {row.seeds} | **{'PASS' if ok else 'FAIL'}** |"
        )
    return "\n".join(lines) + "\n", all_pass


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m rl4eng.bench plants",
        description="PPO and DQN with default settings on plants declared from their physics, "
        "each run one timed command; the report, and PASS/FAIL against 'beats pid_tuned (mean "
        "score and P > 0.5) within the budget per whole command'.",
    )
    parser.add_argument("--seeds", type=int, default=5, help="seeds 0..N-1 per pair (default 5)")
    parser.add_argument(
        "--plants",
        default=",".join(DEFAULT_PLANTS),
        help="comma-separated plant modules, each named as its plant (default: %(default)s)",
    )
    parser.add_argument(
        "--plants-dir",
        type=Path,
        default=_default_plants_dir(),
        help="folder of the plant modules, put on PYTHONPATH (default: the checkout's tests/plants)",
    )
    parser.add_argument("--algos", default=",".join(ALGOS), help="default: %(default)s")
    parser.add_argument("--budget", type=float, default=60.0, help="seconds per whole command (60)")
    parser.add_argument("--out", type=Path, help="default outputs/bench/plants/<date>_<time>")
    parser.add_argument("--tiny", action="store_true", help="tiny budgets: a smoke test")
    parser.add_argument(
        "--jobs", type=int, default=1, help="runs at once (default 1: timings clean)"
    )
    parser.add_argument("overrides", nargs="*", help="extra Hydra overrides for every run")
    docs.add_arguments(parser, "plants", PAGE)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m rl4eng.bench plants``; returns the exit status."""
    parser = _parser()
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    if args.seeds < 1:
        parser.error(f"--seeds={args.seeds} is invalid: it must be >= 1")
    if args.jobs < 1:
        parser.error(f"--jobs={args.jobs} is invalid: it must be >= 1")
    plants = [p.strip() for p in args.plants.split(",") if p.strip()]
    algos = [a.strip() for a in args.algos.split(",") if a.strip()]
    missing = [p for p in plants if not (args.plants_dir / f"{p}.py").is_file()]
    if missing:
        parser.error(
            f"no module {missing[0]}.py in {args.plants_dir}: give --plants-dir (the folder of "
            "the plant modules) or --plants"
        )
    if args.from_dir is not None:
        parser.error("--from is not supported by bench plants: it renders while it runs")
    docs_dir = docs.docs_dir(args, PAGE, smoke=args.tiny)
    try:
        if docs_dir is not None:
            docs.check_pages({docs_dir / PAGE: [("plants", None)]})
    except docs.DocsError as exc:
        print(f"rl4eng: error: {exc}", file=sys.stderr)
        return 2
    out_dir = args.out or Path("outputs/bench/plants") / datetime.now().strftime(
        "%Y-%m-%d_%H-%M-%S"
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    path = os.pathsep.join(
        filter(None, [str(args.plants_dir.resolve()), os.environ.get("PYTHONPATH")])
    )
    env = dict(os.environ, RL_WARNINGS="False", RL4ENG_PLUGINS=",".join(plants), PYTHONPATH=path)
    jobs = [
        (plant, algo, seed, out_dir / f"{plant}_{algo}_{seed}")
        for plant in plants
        for algo in algos
        for seed in range(args.seeds)
    ]
    print(
        f"{len(jobs)} runs{' (tiny budgets)' if args.tiny else ''} into {out_dir}, {args.jobs} at once"
    )

    def one(job):
        plant, algo, seed, folder = job
        cmd = run_command(plant, algo, seed, folder, tiny=args.tiny, overrides=args.overrides)
        rc, seconds = _run(cmd, env, out_dir / f"{folder.name}.log")
        print(f"{folder.name}: exit {rc}, {seconds:.1f} s", flush=True)
        return job, rc, seconds

    start = time.perf_counter()
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        done = list(pool.map(one, jobs))
    seconds: dict[tuple[str, str], list[float]] = {}
    training: dict[tuple[str, str], list[float]] = {}
    timings = {}
    for (plant, algo, _, folder), rc, wall in done:
        timings[folder.name] = {"exit": rc, "seconds": wall}
        if rc == 0:
            seconds.setdefault((plant, algo), []).append(wall)
            train_s = _training_seconds(folder)
            if train_s is not None:
                training.setdefault((plant, algo), []).append(train_s)
                timings[folder.name]["train_seconds"] = train_s
    finished = [job[3] for job, rc, _ in done if rc == 0]
    atomic_write(out_dir / "timings.json", json.dumps(timings, indent=1))
    if not finished:
        print(f"rl4eng: error: no run finished (see the logs in {out_dir})", file=sys.stderr)
        return 2
    try:
        report = load_report(finished)
    except ReportError as exc:
        print(f"rl4eng: error: {exc}", file=sys.stderr)
        return 2
    written = write_report(report, out_dir)
    for group in report.groups:
        print(f"\n## {group.label}\n\n{group_table(group)}", end="")
    seconds = {(p, a): seconds.get((p, a), []) for p in plants for a in algos}
    table, passed = check_plants(report, seconds, args.budget, training)
    note = (
        "Tiny budgets (smoke test): the targets are not expected to pass.\n\n" if args.tiny else ""
    )
    atomic_write(out_dir / "targets.md", f"# Plants declared from their physics\n\n{note}{table}")
    print(f"\n## Targets{' (tiny budgets: not expected to pass)' if args.tiny else ''}\n\n{table}")
    summary = f"{len(finished)}/{len(jobs)} runs finished in {time.perf_counter() - start:.1f} s"
    print(f"{summary}; wrote {', '.join(str(p) for p in written)}, {out_dir / 'targets.md'}")
    if docs_dir is not None:
        command = f"python -m rl4eng.bench plants --seeds {args.seeds} --jobs {args.jobs}"
        made = " ".join(f"_{line}_" for line in provenance_lines(report.runs))
        body = (
            f"{table}\n`{command}`, each run one whole command: {summary}. Score: `pid` 0, "
            f"`optimal` 1; P(> `{RIVAL}`): the paired probability over the evaluation starts.\n\n"
            f"{made}"
        )
        for page in docs.write_blocks({docs_dir / PAGE: [("plants", None, body)]}):
            print(f"docs: wrote {page}")
    return 0 if passed or args.tiny else 1
