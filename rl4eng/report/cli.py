"""``python -m rl4eng.report PATH [PATH ...]``: the command line of the report."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from rl4eng.errors import ConfigError
from rl4eng.report.read import ReportError, expand_paths
from rl4eng.report.stats import load_report
from rl4eng.report.write import group_table, write_report

__all__ = ["main"]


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
    first = expand_paths(paths[:1])[0]
    return first.parent if first.is_file() else first
