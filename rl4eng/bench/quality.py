"""``python -m rl4eng.bench quality``: every env x algo x 5 seeds, the report, and the targets.

One Hydra multirun of ``python -m rl4eng.train`` with the default budgets and the per-pair settings
of ``conf/env_algo/``: every plant that declares targets (tank, battery, grid world, market
battery) x every algorithm (ppo, dqn, qlearning) x ``--seeds`` seeds. On the tank, ppo learns the
continuous inflow while dqn and qlearning learn the 5 discrete flow rates (``rl4eng.train``
switches them), each scored against the optimum of its own action space. A target with settings
beside the defaults (the market battery's day-ahead preset) gets a multirun of its own in
``variants/<env>_<algo>_<k>``. Then ``rl4eng.report`` over each sweep folder, and the table of
the quality targets with PASS/FAIL from the measured means::

    python -m rl4eng.bench quality                         # 65 runs, the targets of the README
    python -m rl4eng.bench quality --jobs 4 --out outputs/bench/quality/main
    python -m rl4eng.bench quality --tiny --seeds 2        # smoke test: tiny budgets (~1 min)
    python -m rl4eng.bench quality device=cuda             # extra overrides go to every run

Runs go through the joblib launcher (``--jobs`` parallel runs, default: every core) when the
``sweep`` extra is installed, else one after the other through Hydra's basic launcher; the bench
says which. Exit status: 0 when every target passes (always with ``--tiny``, whose budgets are far
too small to reach them), 1 when one fails or is missing, 2 when the sweep could not start.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

from rl4eng.io import atomic_write, open_no_follow
from rl4eng.report import GroupReport, Report, ReportError, group_table, load_report, write_report

__all__ = ["ALGOS", "ENVS", "TARGETS", "Target", "check_targets", "main", "sweep_command"]

ALGOS = ("ppo", "dqn", "qlearning")

#: the overrides of ``--tiny``: budgets that finish in about a second per run.
TINY = (
    "algo.total_frames=2048",
    "algo.eval_interval=1024",
    "eval.episodes=50",
    "periodic_eval_episodes=10",
)

# Equal-to-the-optimum targets allow for floating point in the mean over seeds.
_EPS = 1e-9


@dataclass(frozen=True)
class Target:
    """One quality target: a mean over seeds that must reach ``threshold``.

    Attributes:
        env: the plant.
        action_mode: the tank's action space (``None`` for the other plants).
        algo: the algorithm.
        metric: ``"score"`` or a metric of the report (``success``, ``optimal_savings_share``).
        threshold: the mean over seeds must be at least this.
        overrides: settings beside the defaults; such a target runs in a sweep of its own
            (``variants/<env>_<algo>_<k>`` in the bench's folder).
    """

    env: str
    action_mode: str | None
    algo: str
    metric: str
    threshold: float
    overrides: tuple[str, ...] = ()

    def describe(self) -> str:
        """The target as the table shows it, e.g. ``score >= 0.995``."""
        return f"{self.metric} {'=' if self.threshold >= 1.0 else '>='} {_show(self.metric, self.threshold)}"


def _show(metric: str, value: float) -> str:
    if metric in ("success", "optimal_savings_share"):
        return f"{value:.1%}" if 0 < value < 1 else f"{value:.0%}"
    return f"{value:.3f}"


def _declared_targets() -> tuple[Target, ...]:
    from rl4eng.plants import PLANTS

    plants = sorted(PLANTS.values(), key=lambda p: p.order)
    return tuple(
        Target(p.name, t.action_mode, t.algo, t.metric, t.threshold, tuple(t.overrides))
        for p in plants
        for t in p.quality_targets
    )


#: the quality targets of the README: what each plant declares its algorithms' defaults reach.
TARGETS: tuple[Target, ...] = _declared_targets()
#: the plants the benchmark trains on with their defaults: those that declare such targets.
ENVS = tuple(dict.fromkeys(t.env for t in TARGETS if not t.overrides))
#: the settings beside the defaults that targets name: (env, algo, overrides), each its own sweep.
VARIANTS: tuple[tuple[str, str, tuple[str, ...]], ...] = tuple(
    dict.fromkeys((t.env, t.algo, t.overrides) for t in TARGETS if t.overrides)
)


def _find_group(report: Report, env: str, action_mode: str | None) -> GroupReport | None:
    for group in report.groups:
        if group.env == env and (action_mode is None or group.action_mode == action_mode):
            return group
    return None


def check_targets(report: Report, targets: Sequence[Target] = TARGETS) -> tuple[str, bool]:
    """The markdown table of ``targets`` measured in ``report``, and whether all of them pass.

    A target whose agent has no finished run is ``MISSING`` (and fails).
    """
    header = "| env | algo | actions | target | measured (mean over seeds) | seeds | result |"
    lines = [header, "|---|---|---|---|---|---|---|"]
    all_pass = True
    for t in targets:
        group = _find_group(report, t.env, t.action_mode)
        rows = group.agent_rows(t.algo) if group is not None else []
        row = rows[0] if rows else None
        value = None
        if row is not None:
            value = row.score if t.metric == "score" else row.metrics.get(t.metric)
        if value is None or not math.isfinite(value):
            result, measured, seeds = "MISSING", "–", "0" if row is None else str(row.seeds)
        else:
            result = "PASS" if value >= t.threshold - _EPS else "FAIL"
            measured = _show(t.metric, value)
            if t.metric == "score" and row.score_ci is not None and math.isfinite(row.score_ci[0]):
                measured += f" [{row.score_ci[0]:.3f}, {row.score_ci[1]:.3f}]"
            seeds = str(row.seeds)
        all_pass &= result == "PASS"
        actions = t.action_mode or "–"
        algo = f"{t.algo} ({' '.join(t.overrides)})" if t.overrides else t.algo
        lines.append(
            f"| {t.env} | {algo} | {actions} | {t.describe()} | {measured} | {seeds} | "
            f"**{result}** |"
        )
    return "\n".join(lines) + "\n", all_pass


def _quote(value: str) -> str:
    """A Hydra override value that stays one string (a path with a comma is no sweep)."""
    return "'" + value.replace("\\", "\\\\").replace("'", "\\'") + "'"


def _joblib_installed() -> bool:
    try:
        return importlib.util.find_spec("hydra_plugins.hydra_joblib_launcher") is not None
    except ModuleNotFoundError:  # no Hydra plugin at all
        return False


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def sweep_command(
    out_dir: Path,
    *,
    seeds: int,
    jobs: int | None,
    tiny: bool,
    joblib: bool,
    overrides: Sequence[str] = (),
    envs: Sequence[str] = ENVS,
    algos: Sequence[str] = ALGOS,
) -> list[str]:
    """The ``python -m rl4eng.train -m ...`` command of the benchmark (or of one variant)."""
    cmd = [
        sys.executable,
        "-m",
        "rl4eng.train",
        "-m",
        f"env={','.join(envs)}",
        f"algo={','.join(algos)}",
        f"seed={','.join(str(s) for s in range(seeds))}",
        "progress=false",
        f"hydra.sweep.dir={_quote(str(out_dir.resolve()))}",
    ]
    if joblib:
        cmd += ["hydra/launcher=joblib", f"hydra.launcher.n_jobs={jobs or _cores()}"]
    if tiny:
        cmd += list(TINY)
    return cmd + list(overrides)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m rl4eng.bench quality",
        description="Every env x algo x seeds through a Hydra multirun of rl4eng.train, then the "
        "report across seeds and the quality targets with PASS/FAIL.",
    )
    parser.add_argument("--seeds", type=int, default=5, help="seeds 0..N-1 per pair (default 5)")
    parser.add_argument(
        "--out",
        type=Path,
        help="sweep folder (default outputs/bench/quality/<date>_<time>); the report goes there",
    )
    parser.add_argument(
        "--tiny", action="store_true", help="tiny budgets: a smoke test of the whole path"
    )
    parser.add_argument(
        "--jobs",
        type=int,
        help="parallel runs with the joblib launcher (default: every core of this machine)",
    )
    parser.add_argument(
        "overrides", nargs="*", help="extra Hydra overrides for every run, e.g. device=cuda"
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m rl4eng.bench quality``; returns the exit status."""
    parser = _parser()
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    if args.seeds < 1:
        parser.error(f"--seeds={args.seeds} is invalid: it must be >= 1")
    if args.jobs is not None and args.jobs < 1:
        parser.error(f"--jobs={args.jobs} is invalid: it must be >= 1")
    out_dir = args.out or Path("outputs/bench/quality") / datetime.now().strftime(
        "%Y-%m-%d_%H-%M-%S"
    )
    joblib = _joblib_installed()
    runs = (len(ENVS) * len(ALGOS) + len(VARIANTS)) * args.seeds
    if joblib:
        print(f"launcher: joblib, {args.jobs or _cores()} parallel runs")
    else:
        print(
            "launcher: basic, one run after the other (pip install -e '.[sweep]' for the joblib "
            "launcher and parallel runs)"
        )
    if args.jobs is not None and not joblib:
        print("note: --jobs needs the joblib launcher: ignored")
    common = {"seeds": args.seeds, "jobs": args.jobs, "tiny": args.tiny, "joblib": joblib}
    # the defaults of every pair, then each variant a target names in a folder of its own
    defaults = tuple(t for t in TARGETS if not t.overrides)
    sweeps = [(out_dir, sweep_command(out_dir, overrides=args.overrides, **common), defaults)]
    for k, (env_name, algo, overrides) in enumerate(VARIANTS):
        folder = out_dir / "variants" / f"{env_name}_{algo}_{k}"
        cmd = sweep_command(
            folder,
            overrides=[*overrides, *args.overrides],
            envs=[env_name],
            algos=[algo],
            **common,
        )
        named = tuple(
            t for t in TARGETS if (t.env, t.algo, t.overrides) == (env_name, algo, overrides)
        )
        sweeps.append((folder, cmd, named))
    out_dir.mkdir(parents=True, exist_ok=True)
    log_path = out_dir / "sweep.log"
    print(f"{runs} runs{' (tiny budgets)' if args.tiny else ''} into {out_dir}; log: {log_path}")
    start = time.perf_counter()
    env = dict(os.environ, RL_WARNINGS="False")
    rcs = []
    with open_no_follow(log_path, "w") as log:
        for folder, cmd, _ in sweeps:
            folder.mkdir(parents=True, exist_ok=True)
            print("$ python " + " ".join(cmd[1:]), flush=True)
            log.write("$ python " + " ".join(cmd[1:]) + "\n")
            proc = subprocess.Popen(
                cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
            )
            assert proc.stdout is not None
            for line in proc.stdout:
                log.write(line)
                # The console gets the progress (Hydra's job lines) and the errors; the runs'
                # comparison tables stay in the log.
                if "[HYDRA]" in line or "rl4eng: error" in line or "Traceback" in line:
                    print(line.rstrip(), flush=True)
            rcs.append(proc.wait())
    rc = max(rcs)
    sweep_s = time.perf_counter() - start
    print(f"sweep: {sweep_s:.1f} s, exit status {rc}")

    start = time.perf_counter()
    tables, all_pass, finished, written = [], True, 0, []
    for folder, _, targets in sweeps:
        # the defaults' folder holds the variants' folders: its report reads its own runs only
        paths = [folder]
        if folder == out_dir:
            paths = sorted(p for p in folder.iterdir() if p.is_dir() and p.name != "variants")
        try:
            report = load_report(paths or [folder])
        except ReportError as exc:
            print(f"rl4eng: error: {exc} (see {log_path})", file=sys.stderr)
            return 2
        written += write_report(report, folder)
        finished += len(report.runs)
        for group in report.groups:
            print(f"\n## {group.label}{_settings(folder, out_dir)}\n\n{group_table(group)}", end="")
        for skip in report.skipped:
            print(f"skipped {skip.path.name}: {skip.reason}")
        table, passed = check_targets(report, targets)
        tables.append(table if not tables else "\n".join(table.splitlines()[2:]) + "\n")
        all_pass &= passed
    report_s = time.perf_counter() - start
    targets = "".join(tables)
    atomic_write(
        out_dir / "targets.md",
        "# Quality targets\n\n"
        + (
            "Tiny budgets (smoke test): the targets are not expected to pass.\n\n"
            if args.tiny
            else ""
        )
        + targets,
    )
    print(f"\n## Targets{' (tiny budgets: not expected to pass)' if args.tiny else ''}\n")
    print(targets, end="")
    print(
        f"\n{finished}/{runs} runs finished; sweep {sweep_s:.1f} s, report "
        f"{report_s:.1f} s; wrote {', '.join(str(p) for p in written)}, {out_dir / 'targets.md'}"
    )
    if rc != 0:
        return 2 if not finished else 1
    return 0 if all_pass or args.tiny else 1


def _settings(folder: Path, out_dir: Path) -> str:
    """How a report heading names a variant's folder (nothing for the defaults' sweep)."""
    return "" if folder == out_dir else f" ({folder.relative_to(out_dir)})"
