"""What ``python -m rl4eng.train`` / ``rl4eng.evaluate`` do before their heavy imports (stdlib only).

Loading torch, TorchRL and Hydra takes about 3 s. A Ctrl-C in that time used to end in a
KeyboardInterrupt traceback from somewhere inside ``import torch``; SIGTERM killed the process by
the signal. :func:`exit_quietly_on_interrupt` makes both one line and the usual exit status
(130, 143). While the imports run, the handler ends the process at once (``os._exit``): an exit
raised as ``SystemExit`` can be swallowed by the code it lands in (a finalizer run by the garbage
collector, a C extension calling back into Python, a bare ``except``), and the run then went on
as if no signal had come. Nothing has been written yet, so there is nothing to clean up. Once the
command starts (:func:`imports_done`), the handler raises ``SystemExit`` as before, so that
``finally`` blocks run; while a run trains, TorchRL's ``StopOnSignal`` takes over (checkpoint,
then exit) and restores this handler when it is done.

The same call makes a :class:`~rl4eng.errors.ConfigError` or
:class:`~rl4eng.errors.PluginError` that escapes the command's imports (a plant plugin named in
``RL4ENG_PLUGINS`` that is missing or fails on import: plugins load when ``rl4eng.plants`` is
first imported, before any command code runs) one line, ``rl4eng: error: ...``, exit status 2.
"""

from __future__ import annotations

import os
import signal
import sys

__all__ = ["exit_quietly_on_interrupt", "imports_done"]


def _message(signal_number: int) -> str:
    return f"rl4eng: interrupted by {signal.Signals(signal_number).name}"


def _exit_now(signal_number: int, frame) -> None:
    try:
        os.write(2, f"{_message(signal_number)}\n".encode())
    finally:
        os._exit(128 + signal_number)


def _exit(signal_number: int, frame) -> None:
    print(_message(signal_number), file=sys.stderr)
    sys.exit(128 + signal_number)


def _one_line_errors(kind: type[BaseException], exc: BaseException, tb) -> None:
    from rl4eng.errors import ConfigError, PluginError

    if not isinstance(exc, (ConfigError, PluginError)):
        _previous_hook(kind, exc, tb)
        return
    print(f"rl4eng: error: {' '.join(str(exc).split())}", file=sys.stderr, flush=True)
    sys.stdout.flush()
    # The interpreter would exit with status 1 after the hook: a config error's status is 2.
    os._exit(2)


_previous_hook = sys.excepthook


def exit_quietly_on_interrupt() -> None:
    """SIGINT and SIGTERM end the command with one line and status 128 + the signal number.

    A config or plugin error that escapes the command's imports ends it with one line too.
    """
    signal.signal(signal.SIGINT, _exit_now)
    signal.signal(signal.SIGTERM, _exit_now)
    sys.excepthook = _one_line_errors


def imports_done() -> None:
    """From here on a signal raises ``SystemExit`` (no-op unless the handler above is in place)."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        if signal.getsignal(sig) is _exit_now:
            signal.signal(sig, _exit)
