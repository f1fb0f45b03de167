"""``python -m rl4eng.bench quality``: every env x algo x 5 seeds, the report, and the targets.

One Hydra multirun of ``python -m rl4eng.train`` with the default budgets and the per-pair settings
of ``conf/env_algo/``: every plant that declares targets (tank, battery, grid world, market
battery) x every algorithm (ppo, dqn, qlearning) x ``--seeds`` seeds. On the tank, ppo learns the
continuous inflow while dqn and qlearning learn the 5 discrete flow rates (``rl4eng.train``
switches them), each scored against the optimum of its own action space. A target with settings
beside the defaults (the market battery's day-ahead preset) gets a multirun of its own in
``variants/<env>_<algo>_<k>``. Then ``rl4eng.report`` over each sweep folder, and the table of
the quality targets with PASS/FAIL from the measured means::

    python -m rl4eng.bench quality                         # 65 runs, docs/results/quality.md
    python -m rl4eng.bench quality --jobs 4 --out outputs/bench/quality/main
    python -m rl4eng.bench quality --tiny --seeds 2        # smoke test: tiny budgets (~1 min)
    python -m rl4eng.bench quality device=cuda             # extra overrides go to every run
    python -m rl4eng.bench quality --from outputs/bench/quality/main   # only re-render the docs

Run from a checkout, it writes its tables, the targets and the two figures into
``docs/results/quality.md`` (between the markers :mod:`rl4eng.bench.docs` describes), the headline
table into ``README.md`` and the figures into ``docs/img/``; ``--docs DIR`` names another docs
folder, ``--no-docs`` writes none, and ``--tiny`` writes none unless ``--docs`` is given.

Runs go through the joblib launcher (``--jobs`` parallel runs, default: every core) when the
``sweep`` extra is installed, else one after the other through Hydra's basic launcher; the bench
says which. Exit status: 0 when every target passes (always with ``--tiny``, whose budgets are far
too small to reach them), 1 when one fails or is missing, 2 when the sweep could not start.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

from rl4eng.bench import docs
from rl4eng.io import atomic_write, open_no_follow
from rl4eng.report import (
    GroupReport,
    Report,
    ReportError,
    group_table,
    load_report,
    provenance_lines,
    write_report,
)

__all__ = [
    "ALGOS",
    "ENVS",
    "TARGETS",
    "Target",
    "check_targets",
    "main",
    "render_docs",
    "sweep_command",
]

#: the page of the docs folder the tables and figures go to, and the README's headline table.
PAGE = "results/quality.md"
HEADLINE = "headline"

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


#: the quality targets: what each plant declares its algorithms' defaults reach.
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
    separate: bool = False,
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
        # The seeds of a pair in one process (rl4eng.run.seeds: each is the run it would be in
        # a process of its own); --separate-processes for one process per seed.
        f"seed={','.join(str(s) for s in range(seeds))}"
        if separate
        else f"seeds=[{','.join(str(s) for s in range(seeds))}]",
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
        "--compare-with",
        type=Path,
        metavar="OTHER_OUT_DIR",
        help="beside each agent's mean score and CI, those of another finished bench (e.g. one "
        "run with --separate-processes): written to OUT/compare.md",
    )
    parser.add_argument(
        "--separate-processes",
        action="store_true",
        help="one process per seed (default: the seeds of a pair in one process, seeds=[...])",
    )
    parser.add_argument(
        "overrides", nargs="*", help="extra Hydra overrides for every run, e.g. device=cuda"
    )
    docs.add_arguments(parser, "quality", PAGE)
    return parser


def _sweeps(out_dir: Path) -> list[tuple[Path, tuple[Target, ...]]]:
    """Each sweep folder of a benchmark and the targets its report is checked against."""
    defaults = tuple(t for t in TARGETS if not t.overrides)
    sweeps = [(out_dir, defaults)]
    for k, (env_name, algo, overrides) in enumerate(VARIANTS):
        named = tuple(
            t for t in TARGETS if (t.env, t.algo, t.overrides) == (env_name, algo, overrides)
        )
        sweeps.append((out_dir / "variants" / f"{env_name}_{algo}_{k}", named))
    return sweeps


def _load(folder: Path, out_dir: Path) -> Report:
    """The report of one sweep folder (the defaults' folder holds the variants': left out)."""
    paths = [folder]
    if folder == out_dir:
        paths = sorted(p for p in folder.iterdir() if p.is_dir() and p.name != "variants")
    return load_report(paths or [folder])


def _docs_pages(docs_dir: Path) -> dict[Path, list[tuple[str, str | None]]]:
    """The pages the benchmark writes into, and the parts each holds (the README's is optional)."""
    pages: dict[Path, list[tuple[str, str | None]]] = {docs_dir / PAGE: [("quality", None)]}
    readme = docs_dir.resolve().parent / "README.md"
    if readme.is_file() and docs.marker("quality", HEADLINE, False) in readme.read_text():
        pages[readme] = [("quality", HEADLINE)]
    return pages


def _run_sweeps(
    sweeps: Sequence[tuple[Path, list[str]]], out_dir: Path, *, side_by_side: bool
) -> list[int]:
    """Run each sweep's command, its output into its folder's ``sweep.log``; their exit statuses.

    The console gets each sweep's progress (Hydra's job lines, prefixed with a variant's folder)
    and its errors; the runs' comparison tables stay in the logs.
    """
    env = dict(os.environ, RL_WARNINGS="False")
    printing = threading.Lock()

    def run(folder: Path, cmd: list[str]) -> int:
        folder.mkdir(parents=True, exist_ok=True)
        prefix = "" if folder == out_dir else f"[{folder.relative_to(out_dir)}] "
        with printing:
            print("$ python " + " ".join(cmd[1:]), flush=True)
        with open_no_follow(folder / "sweep.log", "w") as log:
            log.write("$ python " + " ".join(cmd[1:]) + "\n")
            proc = subprocess.Popen(
                cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
            )
            assert proc.stdout is not None
            for line in proc.stdout:
                log.write(line)
                if "[HYDRA]" in line or "rl4eng: error" in line or "Traceback" in line:
                    with printing:
                        print(prefix + line.rstrip(), flush=True)
            return proc.wait()

    if not side_by_side:
        return [run(folder, cmd) for folder, cmd in sweeps]
    with ThreadPoolExecutor(max_workers=len(sweeps)) as pool:
        return list(pool.map(lambda sweep: run(*sweep), sweeps))


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m rl4eng.bench quality``; returns the exit status."""
    parser = _parser()
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    if args.seeds < 1:
        parser.error(f"--seeds={args.seeds} is invalid: it must be >= 1")
    if args.jobs is not None and args.jobs < 1:
        parser.error(f"--jobs={args.jobs} is invalid: it must be >= 1")
    docs_dir = docs.docs_dir(args, PAGE, smoke=args.tiny)
    try:  # the pages are checked before any work, not after an hour of training
        if docs_dir is not None:
            docs.check_pages(_docs_pages(docs_dir))
        if args.from_dir is not None and args.compare_with is not None:
            _compare(_loaded(args.from_dir), args.from_dir, args.compare_with)
            if docs_dir is None:
                return 0
        if args.from_dir is not None:
            return _render_from(args.from_dir, docs_dir)
    except (docs.DocsError, ReportError) as exc:
        print(f"rl4eng: error: {exc}", file=sys.stderr)
        return 2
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
    common = {
        "seeds": args.seeds,
        "jobs": args.jobs,
        "tiny": args.tiny,
        "joblib": joblib,
        "separate": args.separate_processes,
    }
    # the defaults of every pair, then each variant a target names in a folder of its own
    sweeps = []
    for folder, targets in _sweeps(out_dir):
        if folder == out_dir:
            cmd = sweep_command(out_dir, overrides=args.overrides, **common)
        else:
            env_name, algo, overrides = targets[0].env, targets[0].algo, targets[0].overrides
            cmd = sweep_command(
                folder,
                overrides=[*overrides, *args.overrides],
                envs=[env_name],
                algos=[algo],
                **common,
            )
        sweeps.append((folder, cmd, targets))
    out_dir.mkdir(parents=True, exist_ok=True)
    log_path = out_dir / "sweep.log"
    print(
        f"{runs} runs{' (tiny budgets)' if args.tiny else ''} into {out_dir}; log: {log_path} "
        "(a variant's: sweep.log in its folder)"
    )
    start = time.perf_counter()
    # With parallel runs the variants' sweeps run beside the defaults' (each a job or a few: on
    # their own they would leave cores idle); one after the other with the basic launcher.
    rcs = _run_sweeps([(f, cmd) for f, cmd, _ in sweeps], out_dir, side_by_side=joblib)
    rc = max(rcs)
    sweep_s = time.perf_counter() - start
    print(f"sweep: {sweep_s:.1f} s, exit status {rc}")

    start = time.perf_counter()
    tables, all_pass, finished, written, reports = [], True, 0, [], []
    for folder, _, targets in sweeps:
        try:
            report = _load(folder, out_dir)
        except ReportError as exc:
            print(f"rl4eng: error: {exc} (see {folder / 'sweep.log'})", file=sys.stderr)
            return 2
        written += write_report(report, folder)
        finished += len(report.runs)
        reports.append((folder, report))
        for group in report.groups:
            print(f"\n## {group.label}{_settings(folder, out_dir)}\n\n{group_table(group)}", end="")
        for skip in report.skipped:
            print(f"skipped {skip.path.name}: {skip.reason}")
        table, passed = check_targets(report, targets)
        tables.append(table if not tables else "\n".join(table.splitlines()[2:]) + "\n")
        all_pass &= passed
    report_s = time.perf_counter() - start
    if args.compare_with is not None:
        _compare(reports, out_dir, args.compare_with)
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
    # What made the numbers, for the docs (and for `--from` later): the command and its time.
    command = ["python -m rl4eng.bench quality", f"--seeds {args.seeds}"]
    command += [f"--jobs {args.jobs}"] * (args.jobs is not None) + ["--tiny"] * args.tiny
    meta = {
        "command": " ".join(command + list(args.overrides)),
        "sweep_s": round(sweep_s, 1),
        "runs": runs,
        "finished": finished,
        "tiny": args.tiny,
        "date": datetime.now().strftime("%Y-%m-%d"),
    }
    atomic_write(out_dir / "bench.json", json.dumps(meta, indent=1) + "\n")
    print(f"\n## Targets{' (tiny budgets: not expected to pass)' if args.tiny else ''}\n")
    print(targets, end="")
    print(
        f"\n{finished}/{runs} runs finished; sweep {sweep_s:.1f} s, report "
        f"{report_s:.1f} s; wrote {', '.join(str(p) for p in written)}, {out_dir / 'targets.md'}"
    )
    if docs_dir is not None:
        try:
            pages = render_docs(out_dir, docs_dir, reports=reports)
        except docs.DocsError as exc:
            print(f"rl4eng: error: {exc}", file=sys.stderr)
            return 2
        print(f"docs: wrote {', '.join(str(p) for p in pages)}")
    else:
        print("docs: not written (--docs DIR writes them)")
    if rc != 0:
        return 2 if not finished else 1
    return 0 if all_pass or args.tiny else 1


def side_by_side(
    ours: Sequence[tuple[Path, Report]], theirs: Sequence[tuple[Path, Report]], names=("A", "B")
) -> str:
    """Each agent's mean score and 95% CI across seeds in two benches, group by group: a
    markdown table with whether the two intervals overlap."""

    def rows(reports):
        out = {}
        for folder, report in reports:
            # a variant's sweep (variants/<env>_<algo>_<k>) apart from the defaults' groups
            variant = folder.name if folder is not None and folder.parent.name == "variants" else ""
            for group in report.groups:
                for row in group.rows:
                    if row.kind == "agent" and row.score is not None:
                        label = f"{group.label} ({variant})" if variant else group.label
                        out[(label, row.policy)] = row
        return out

    a, b = rows(ours), rows(theirs)
    lines = [
        f"| group | agent | seeds {names[0]} | score {names[0]} [95% CI] | seeds {names[1]} "
        f"| score {names[1]} [95% CI] | difference | CIs overlap |",
        "|---|---|---|---|---|---|---|---|",
    ]
    overlap = 0
    for key, row in a.items():
        other = b.get(key)
        if other is None:
            continue

        def cell(r):
            lo, hi = r.score_ci if r.score_ci else (r.score, r.score)
            return f"{r.score:.3f} [{lo:.3f}, {hi:.3f}]"

        lo_a, hi_a = row.score_ci or (row.score, row.score)
        lo_b, hi_b = other.score_ci or (other.score, other.score)
        meets = lo_a <= hi_b and lo_b <= hi_a
        overlap += meets
        lines.append(
            f"| {key[0]} | `{key[1]}` | {row.seeds} | {cell(row)} | {other.seeds} | {cell(other)} "
            f"| {row.score - other.score:+.3f} | {'yes' if meets else '**no**'} |"
        )
    compared = len(lines) - 2
    lines.append("")
    lines.append(f"{overlap} of {compared} agents' intervals overlap.")
    return "\n".join(lines) + "\n"


def _loaded(out_dir: Path) -> list[tuple[Path, Report]]:
    """The reports of a finished bench's sweeps (a sweep with no finished run left out)."""
    reports = []
    for folder, _ in _sweeps(out_dir):
        try:
            reports.append((folder, _load(folder, out_dir)))
        except (ReportError, FileNotFoundError):
            continue
    return reports


def _compare(reports, out_dir: Path, other_dir: Path) -> None:
    """``--compare-with``: OUT/compare.md, this bench's agents beside another's."""
    theirs = _loaded(other_dir)
    text = f"# This bench ({out_dir}) beside {other_dir}\n\n" + side_by_side(
        reports, theirs, names=("here", "there")
    )
    atomic_write(out_dir / "compare.md", text)
    print(f"\n{text}")


def _render_from(out_dir: Path, docs_dir: Path | None) -> int:
    """``--from OUT_DIR``: the docs rendered from a finished benchmark, nothing run again."""
    if not (out_dir / "multirun.yaml").is_file() and not any(out_dir.glob("*/results.json")):
        raise ReportError(
            f"{out_dir} holds no benchmark output (no multirun.yaml, no run folder): --from "
            "names the --out folder of an earlier `python -m rl4eng.bench quality`"
        )
    if docs_dir is None:
        raise docs.DocsError(
            "--from renders the docs, but none are to be written: give --docs DIR (or run from "
            "the project's folder, which holds docs/" + PAGE + ")"
        )
    pages = render_docs(out_dir, docs_dir)
    print(f"docs: wrote {', '.join(str(p) for p in pages)} from {out_dir}")
    return 0


def render_docs(
    out_dir: Path,
    docs_dir: Path,
    *,
    reports: Sequence[tuple[Path, Report]] | None = None,
) -> list[Path]:
    """Write a finished benchmark's tables, targets and figures into the docs.

    ``docs_dir/results/quality.md`` gets every table of the report, the targets with PASS/FAIL,
    the two figures (copied into ``docs_dir/img/``) and what made them; the README beside
    ``docs_dir`` gets the headline table when it holds its markers.

    Args:
        out_dir: the benchmark's folder (``--out``).
        docs_dir: the docs folder.
        reports: the reports of its sweep folders when the caller built them already.

    Returns:
        The pages and figures written.

    Raises:
        DocsError: a page or its markers are missing.
        ReportError: a sweep folder holds no finished run.
    """
    if reports is None:
        reports = [(f, _load(f, out_dir)) for f, _ in _sweeps(out_dir) if f.is_dir()]
    targets = dict(_sweeps(out_dir))
    meta_path = out_dir / "bench.json"
    meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
    page = docs_dir / PAGE
    runs = [r for _, report in reports for r in report.runs]
    made = meta.get("command") or "python -m rl4eng.bench quality"
    when = f" in {meta['sweep_s']:.0f} s of sweep" if meta.get("sweep_s") else ""
    lines = [
        f"_Generated by `{made}`{when}: {len(runs)} finished runs, read from the folder "
        f"`{out_dir.name}`. Re-render with `python -m rl4eng.bench quality --from OUT_DIR`._",
        "",
        *(f"_{line}_" for line in provenance_lines(runs)),
        "",
    ]
    if meta.get("tiny"):
        lines += ["**Tiny budgets (a smoke test): these numbers mean nothing.**", ""]
    target_tables = []
    for folder, report in reports:
        for group in report.groups:
            n_runs = sum(len(r.runs) for r in group.rows)
            lines += [
                f"### {group.label}{_variant(folder, out_dir)}",
                "",
                f"{n_runs} run{'s' if n_runs != 1 else ''} · {group.episodes} paired evaluation "
                f"starts (eval seed "
                f"{group.eval_seed}) · score 0 = `{group.reference}`, 1 = `optimal`",
                "",
                group_table(group).rstrip("\n"),
                *(f"> note: {note}" for note in group.notes),
                "",
            ]
        table, _ = check_targets(report, targets.get(folder, ()))
        target_tables.append(table if not target_tables else "\n".join(table.splitlines()[2:]))
    lines += ["### Targets", "", "\n".join(t.rstrip("\n") for t in target_tables), ""]
    figures = {}
    report_md = out_dir / "report.md"
    for title, name, caption in docs.report_figures(
        report_md.read_text() if report_md.is_file() else ""
    ):
        if (out_dir / name).is_file():
            figures[out_dir / name] = docs_dir / "img" / name
            lines += [f"### {title}", "", f"![{title}](../img/{name})", "", caption, ""]
    blocks: dict[Path, list[tuple[str, str | None, str]]] = {
        page: [("quality", None, "\n".join(lines))]
    }
    pages = _docs_pages(docs_dir)
    readme = next((p for p in pages if p.name == "README.md"), None)
    if readme is not None:
        blocks[readme] = [("quality", HEADLINE, headline_table(reports, docs_dir, readme))]
    return docs.write_blocks(blocks, figures)


def headline_table(reports: Sequence[tuple[Path, Report]], docs_dir: Path, readme: Path) -> str:
    """The README's short table: each agent's score against the best baseline of its plant."""
    lines = [
        "| plant | agent | score [95% CI] | the best baseline | P(agent > it) |",
        "|---|---|---|---|---|",
    ]
    out_dir = reports[0][0] if reports else Path()
    for folder, report in reports:
        for group in report.groups:
            baselines = [r for r in group.rows if r.kind == "baseline" and r.score is not None]
            best = max(baselines, key=lambda r: r.score, default=None)
            for row in (r for r in group.rows if r.kind == "agent"):
                label = group.label + _variant(folder, out_dir)
                score = "–" if row.score is None else f"{row.score:.3f}"
                if row.score_ci is not None and all(math.isfinite(c) for c in row.score_ci):
                    score += f" [{row.score_ci[0]:.3f}, {row.score_ci[1]:.3f}]"
                if best is None:
                    versus, p = "–", "–"
                else:
                    versus = f"`{best.policy}` {best.score:.3f}"
                    win = row.wins.get(best.policy)
                    p = "–" if win is None else f"{win[0]:.2f}"
                lines.append(f"| {label} | `{row.policy}` | {score} | {versus} | {p} |")
    link = Path(docs_dir.resolve().relative_to(readme.parent.resolve())) / PAGE
    starts = sorted({g.episodes for _, report in reports for g in report.groups})
    lines += [
        "",
        "Score: 0 = the plant's reference baseline, 1 = the exact optimum, on the same "
        f"{' or '.join(map(str, starts))} paired evaluation starts; mean over seeds. Every "
        f"table, the targets and the figures: [{link.as_posix()}]({link.as_posix()}).",
    ]
    return "\n".join(lines)


def _settings(folder: Path, out_dir: Path) -> str:
    """How a report heading names a variant's folder (nothing for the defaults' sweep)."""
    return "" if folder == out_dir else f" ({folder.relative_to(out_dir)})"


def _variant(folder: Path, out_dir: Path) -> str:
    """How the docs name a variant's sweep: by its settings (nothing for the defaults' sweep)."""
    targets = dict(_sweeps(out_dir)).get(folder)
    if folder == out_dir or not targets:
        return ""
    return f" ({' '.join(targets[0].overrides)})"
