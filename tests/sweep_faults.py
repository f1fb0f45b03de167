"""Hydra callbacks that make the faults of a parallel sweep happen at a known point.

Used by tests/test_reliability.py (item 1) through ``+hydra.callbacks.fault._target_=...``; they
act only where ``RL4ENG_TEST_FAULT`` is set, so that the sweep's resume runs without them.
"""

from __future__ import annotations

import os
import signal
import time

from hydra.experimental.callback import Callback


class _AfterFirstCheckpoint(Callback):
    """Run ``fault`` in job ``job``'s process right after its first checkpoint is renamed into place."""

    def __init__(self, job: int) -> None:
        self.job = int(job)

    def on_job_start(self, config, **kwargs) -> None:
        if config.hydra.job.num != self.job or not os.environ.get("RL4ENG_TEST_FAULT"):
            return
        replace = os.replace

        def replace_then_fault(src, dst, *args, **kw):
            replace(src, dst, *args, **kw)
            if str(dst).endswith("checkpoint.pt"):  # the checkpoint is on disk: now
                os.replace = replace  # once
                self.fault()

        os.replace = replace_then_fault

    def fault(self) -> None:
        raise NotImplementedError


class KillAfterFirstCheckpoint(_AfterFirstCheckpoint):
    """``kill -9`` of the worker process that runs the job."""

    def fault(self) -> None:
        os.kill(os.getpid(), signal.SIGKILL)


class InterruptAfterFirstCheckpoint(_AfterFirstCheckpoint):
    """Ctrl-C to the sweep (its launcher process), with the job still training when it comes.

    The job waits until the SIGINT the launcher forwards has reached the run's own handler (a
    flag set by that handler, so it cannot slip by), then goes on: it stops at its batch's end.
    """

    def fault(self) -> None:
        seen: list[int] = []
        handler = signal.getsignal(signal.SIGINT)

        def note(signal_number, frame):
            seen.append(signal_number)
            signal.signal(signal.SIGINT, handler)
            handler(signal_number, frame)

        signal.signal(signal.SIGINT, note)
        # The sweep's own process: the launcher that spawned this worker, or this process when
        # the job runs in it (never the test runner that started the sweep).
        sweep = os.getppid()
        if str(sweep) == os.environ["RL4ENG_TEST_FAULT"]:
            sweep = os.getpid()
        os.kill(sweep, signal.SIGINT)
        while not seen:
            time.sleep(0.01)  # interrupted by the signal; its handler runs, then the loop ends
