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
    """Run ``fault`` in the process of job ``job`` right after its first checkpoint is written."""

    def __init__(self, job: int) -> None:
        self.job = int(job)

    def on_job_start(self, config, **kwargs) -> None:
        if config.hydra.job.num != self.job or not os.environ.get("RL4ENG_TEST_FAULT"):
            return
        import rl4eng.checkpoint as checkpoint

        write = checkpoint.atomic_write

        def atomic_write(*args, **kw):
            path = write(*args, **kw)
            checkpoint.atomic_write = write  # once
            self.fault()
            return path

        checkpoint.atomic_write = atomic_write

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
        os.kill(os.getppid(), signal.SIGINT)
        while not seen:
            time.sleep(0.01)  # interrupted by the signal; its handler runs, then the loop ends
