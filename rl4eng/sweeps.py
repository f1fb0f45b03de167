"""What a sweep leaves to say at its end: the Hydra callback that names the failed jobs.

``conf/config.yaml`` registers :class:`SweepFailures`; the launcher (:mod:`rl4eng.launcher`) and
the jobs (:mod:`rl4eng.train`) add the jobs they refused without a failure record.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from hydra.experimental.callback import Callback

__all__ = ["SweepFailures"]


class SweepFailures(Callback):
    """Hydra callback: a multirun whose jobs failed ends with one line and exit status 1.

    Under multirun a failing job records ``failed.json`` in its folder and the launcher goes on
    with the others (see ``rl4eng.train``); without this the sweep would exit 0 whatever failed.
    ``on_multirun_end`` runs in the launching process after every job (any launcher, Optuna
    included) and counts the ``failed.json`` written since the sweep started.
    """

    #: jobs refused without a failure record (their folder held another run), this process.
    refused: list[str] = []

    def on_multirun_start(self, config, **kwargs) -> None:
        self.started = time.time()
        SweepFailures.refused.clear()

    def on_multirun_end(self, config, **kwargs) -> None:
        sweep_dir = Path(config.hydra.sweep.dir)
        started = getattr(self, "started", 0.0) - 1.0  # file times can lag the clock
        failed = [
            p.parent.name
            for p in sorted(sweep_dir.glob("*/failed.json"))
            if p.stat().st_mtime >= started
        ]
        failed += [name for name in SweepFailures.refused if name not in failed]
        if not failed:
            return
        names = ", ".join(failed[:5]) + (f" and {len(failed) - 5} more" if len(failed) > 5 else "")
        print(
            f"rl4eng: error: {len(failed)} job(s) of the sweep failed ({names}): the error and "
            f"its traceback are in each one's failed.json; the other runs are in {sweep_dir}",
            file=sys.stderr,
        )
        sys.exit(1)
