"""What a run writes besides its results: its log file (``train.log``) and its CSV metrics.

* :func:`run_log`: while a Hydra job runs, everything it prints (stdout, and stderr but for the
  progress bar's redraws) and every warning also goes, line by line with a time stamp, to Hydra's
  job log in the run folder (``train.log`` / ``evaluate.log``). The console output is unchanged.
* :func:`quiet_torchrl`: TorchRL's INFO lines (``Initialized LazyTensorStorage ...``, in colour)
  would land inside the progress bar and the log; only its warnings and errors are kept.
* :func:`csv_logger`: TorchRL's CSV logger with a header row in every file.
"""

from __future__ import annotations

import contextlib
import functools
import io
import logging
import os
import sys
from collections.abc import Callable, Iterator
from typing import Any

__all__ = ["CSV_HEADER", "csv_logger", "logged", "quiet_torchrl", "run_log"]

#: the first row of every CSV metric file: the step is the frame count (plant-steps so far).
CSV_HEADER = "frames,value"


def quiet_torchrl() -> None:
    """Keep TorchRL's own logger to warnings and errors (the one place rl4eng sets it).

    TorchRL sets its logger to INFO when it is imported (``RL_LOGGING_LEVEL``), with a coloured
    handler of its own on stdout; its INFO lines say which storage a replay buffer allocated.
    Imported first, so that TorchRL's import cannot set the level back afterwards.
    """
    import torchrl  # noqa: F401

    logging.getLogger("torchrl").setLevel(logging.WARNING)


class _LineTee(io.TextIOBase):
    """A text stream that writes to ``stream`` and sends each complete line to ``handlers``.

    A carriage return starts the line over, as on a terminal: a progress bar that redraws itself
    with ``\\r`` reaches the log once, in the state it was left in.
    """

    def __init__(self, stream: Any, handlers: list[logging.Handler], level: int) -> None:
        self._stream = stream
        self._handlers = handlers
        self._level = level
        self._line = ""

    def write(self, text: str) -> int:
        self._stream.write(text)
        *lines, rest = text.split("\n")
        for part in lines:
            self._emit(self._after_return(self._line + part))
            self._line = ""
        self._line = self._after_return(self._line + rest)
        return len(text)

    @staticmethod
    def _after_return(line: str) -> str:
        return line.rsplit("\r", 1)[-1]

    def _emit(self, line: str) -> None:
        if not line.strip():
            return
        level = self._level
        if line.startswith("rl4eng: error"):
            level = logging.ERROR
        elif "Warning" in line:  # a Python warning: "<file>:<line>: UserWarning: ..."
            level = logging.WARNING
        record = logging.LogRecord("rl4eng", level, __file__, 0, line, None, None)
        for handler in self._handlers:
            handler.handle(record)

    def flush(self) -> None:
        self._stream.flush()

    def close_line(self) -> None:
        """Log what is left of an unterminated line (a progress bar left in place)."""
        if self._line.strip():
            self._emit(self._line)
        self._line = ""

    # The real stream's answers (TextIOBase has its own, which would tell tqdm it has no terminal).
    def isatty(self) -> bool:
        return self._stream.isatty()

    def fileno(self) -> int:
        return self._stream.fileno()

    @property
    def encoding(self) -> str | None:
        return getattr(self._stream, "encoding", None)

    def __getattr__(self, name: str) -> Any:  # anything else of the real stream
        return getattr(self._stream, name)


@contextlib.contextmanager
def run_log() -> Iterator[None]:
    """Copy the job's stdout, stderr and warnings into Hydra's job log file while it runs.

    Does nothing outside Hydra (no file handler on the root logger): a plain ``run(cfg)`` prints
    as usual.
    """
    quiet_torchrl()
    handlers = [h for h in logging.getLogger().handlers if isinstance(h, logging.FileHandler)]
    if not handlers:
        yield
        return
    out, err = sys.stdout, sys.stderr
    tee_out = _LineTee(out, handlers, logging.INFO)
    tee_err = _LineTee(err, handlers, logging.INFO)
    sys.stdout, sys.stderr = tee_out, tee_err
    try:
        yield
    finally:
        for tee in (tee_out, tee_err):
            tee.close_line()
        sys.stdout, sys.stderr = out, err


def logged(job: Callable[[Any], Any]) -> Callable[[Any], Any]:
    """``job`` (a Hydra task function) run inside :func:`run_log`."""

    @functools.wraps(job)
    def run(cfg: Any) -> Any:
        with run_log():
            return job(cfg)

    return run


def csv_logger(out_dir: str | os.PathLike, exp_name: str = "logs"):
    """TorchRL's CSV logger writing ``<out_dir>/<exp_name>/scalars/<name>.csv``, with a header.

    Workaround: TorchRL 0.15's ``CSVExperiment`` writes bare ``step,value`` rows. Here a file that
    is new (or empty) gets :data:`CSV_HEADER` first; one that already has rows (a resumed run
    appending to it) is left as it is.
    """
    from torchrl.record.loggers import CSVLogger
    from torchrl.record.loggers.csv import CSVExperiment

    class HeaderCSVExperiment(CSVExperiment):
        def add_scalar(self, name: str, value: float, global_step: int | None = None) -> None:
            path = os.path.join(self.log_dir, "scalars", f"{name}.csv")
            if path not in self.files and (not os.path.exists(path) or not os.path.getsize(path)):
                os.makedirs(os.path.dirname(path), exist_ok=True)
                self.files[path] = open(path, "a+")  # noqa: SIM115 (CSVExperiment closes it)
                self.files[path].write(CSV_HEADER + "\n")
            super().add_scalar(name, value, global_step)

    class HeaderCSVLogger(CSVLogger):
        def _create_experiment(self) -> CSVExperiment:
            return HeaderCSVExperiment(
                os.path.join(self.log_dir, self.exp_name),
                video_format=self.video_format,
                video_fps=self.video_fps,
            )

    return HeaderCSVLogger(exp_name=exp_name, log_dir=str(out_dir))
