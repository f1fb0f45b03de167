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

==============  ===========================================================================
``read.py``     the runs below the paths given (:func:`find_runs`), and why one was skipped
``stats.py``    runs grouped by env config, one :class:`Row` per policy (:func:`load_report`)
``write.py``    ``report.md``, ``report.csv`` and the figures (:func:`write_report`)
``cli.py``      ``python -m rl4eng.report`` (:func:`main`)
==============  ===========================================================================
"""

from __future__ import annotations

from rl4eng.report.cli import main
from rl4eng.report.read import (
    FAILED,
    RESULTS,
    ReportError,
    RunRecord,
    Skipped,
    declaration,
    find_runs,
    read_run,
)
from rl4eng.report.stats import GroupReport, Report, Row, build_report, load_report
from rl4eng.report.write import REPORT_FILES, group_table, provenance_lines, write_report

__all__ = [
    "FAILED",
    "REPORT_FILES",
    "RESULTS",
    "GroupReport",
    "Report",
    "ReportError",
    "Row",
    "RunRecord",
    "Skipped",
    "build_report",
    "declaration",
    "find_runs",
    "group_table",
    "load_report",
    "main",
    "provenance_lines",
    "read_run",
    "write_report",
]
