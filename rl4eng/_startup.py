"""What ``python -m rl4eng.train`` / ``rl4eng.evaluate`` do before their heavy imports (stdlib only).

Loading torch, TorchRL and Hydra takes about 3 s. A Ctrl-C in that time used to end in a
KeyboardInterrupt traceback from somewhere inside ``import torch``; SIGTERM killed the process by
the signal. :func:`exit_quietly_on_interrupt` makes both one line and the usual exit status
(130, 143). While a run trains, TorchRL's ``StopOnSignal`` takes over (checkpoint, then exit)
and restores this handler when it is done.
"""

from __future__ import annotations

import signal
import sys

__all__ = ["exit_quietly_on_interrupt"]


def _exit(signal_number: int, frame) -> None:
    name = signal.Signals(signal_number).name
    print(f"rl4eng: interrupted by {name}", file=sys.stderr)
    sys.exit(128 + signal_number)


def exit_quietly_on_interrupt() -> None:
    """SIGINT and SIGTERM end the command with one line and status 128 + the signal number."""
    signal.signal(signal.SIGINT, _exit)
    signal.signal(signal.SIGTERM, _exit)
