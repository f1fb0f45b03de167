"""What a run writes besides its results: its log file (``train.log``) and its metrics.

* :func:`run_log`: while a Hydra job runs, everything it prints (stdout, and stderr but for the
  progress bar's redraws) and every warning also goes, line by line with a time stamp, to Hydra's
  job log in the run folder (``train.log`` / ``evaluate.log``). The console output is unchanged.
* :func:`quiet_torchrl`: TorchRL's INFO lines (``Initialized LazyTensorStorage ...``, in colour)
  would land inside the progress bar and the log; only its warnings and errors are kept.
* :func:`make_logger`: the run's metrics logger (TorchRL's CSV, TensorBoard or W&B logger) in
  the run folder; :func:`csv_logger`: TorchRL's CSV logger with a header row in every file.
"""

from __future__ import annotations

import contextlib
import functools
import io
import logging
import os
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from rl4eng.errors import ConfigError
from rl4eng.io import atomic_write, open_no_follow

__all__ = [
    "CSV_HEADER",
    "NoFollowFileHandler",
    "csv_logger",
    "logged",
    "make_logger",
    "quiet_torchrl",
    "run_log",
    "truncate_csv_logs",
]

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
    appending to it) is left as it is. Each file is opened by
    :func:`rl4eng.io.open_no_follow`: a symbolic link planted at its name is refused.
    """
    from torchrl.record.loggers import CSVLogger
    from torchrl.record.loggers.csv import CSVExperiment

    class HeaderCSVExperiment(CSVExperiment):
        def add_scalar(self, name: str, value: float, global_step: int | None = None) -> None:
            path = os.path.join(self.log_dir, "scalars", f"{name}.csv")
            if path not in self.files:
                # Opened here, never through a link (CSVExperiment's own open would follow one).
                os.makedirs(os.path.dirname(path), exist_ok=True)
                self.files[path] = open_no_follow(path, "a+")  # CSVExperiment closes it
                if not os.fstat(self.files[path].fileno()).st_size:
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


def truncate_csv_logs(out_dir: Path, frames: int) -> None:
    """Drop the CSV metric rows logged after ``frames`` (and the final ones): resume appends.

    A run killed after its last checkpoint logged rows the resumed run logs again; without this
    they would appear twice. Rows are ``step,value`` under the header ``CSV_HEADER``, which is
    kept; a half-written row is dropped too.
    """
    root = out_dir / "logs" / "scalars"
    if not root.is_dir():
        return
    for path in sorted(root.rglob("*.csv")):
        final = path.parent.name == "final"
        lines = path.read_text().splitlines(keepends=True)
        kept = []
        for i, line in enumerate(lines):
            if i == 0 and line.rstrip("\r\n") == CSV_HEADER:
                kept.append(line)
                continue
            step, _, value = line.partition(",")
            try:
                keep = line.endswith("\n") and int(step) <= frames and not final
                float(value)
            except ValueError:
                keep = False
            if keep:
                kept.append(line)
        if len(kept) != len(lines):
            atomic_write(path, "".join(kept))


class NoFollowFileHandler(logging.FileHandler):
    """Hydra's job log handler (``train.log``), opening its file by :func:`rl4eng.io.open_no_follow`.

    ``conf/config.yaml`` and ``conf/evaluate.yaml`` name it as ``hydra.job_logging``'s file
    handler: the log is appended to, and a symbolic link planted at its name is refused rather
    than followed (``logging.FileHandler`` would append to the link's target).
    """

    def _open(self):
        mode = self.mode if self.mode in ("a", "w") else "a"
        return open_no_follow(self.baseFilename, mode, encoding=self.encoding, errors=self.errors)


def make_logger(cfg: Any, out_dir: Path, run_name: str, *, resumed_at: int | None = None):
    """The metrics logger of a run, writing into its folder (``None`` for ``backend=none``).

    Args:
        cfg: the ``logger`` config (:class:`rl4eng.config.LoggerConfig`).
        out_dir: the run folder: ``logs/`` (CSV), ``tensorboard/`` or ``wandb/`` go there.
        run_name: the W&B run name.
        resumed_at: the checkpoint frame a resumed run continues from. TensorBoard is told to hide
            the stopped attempt's events after it (``purge_step``); the CSV rows after it are
            dropped before the run starts (:func:`truncate_csv_logs`).

    Raises:
        ConfigError: the backend's package is not installed (the message names the extra).
    """
    from torchrl.record.loggers import get_logger

    backend = cfg.backend
    if backend == "none":
        return None
    if backend == "csv":
        return csv_logger(out_dir)  # get_logger's CSVLogger writes no header row
    try:
        __import__(backend)
    except ImportError:
        raise ConfigError(
            f"logger={backend} needs the {backend} package: pip install -e '.[{backend}]'"
        ) from None
    if backend == "tensorboard":
        return _resumable_tensorboard_logger(out_dir, resumed_at)  # get_logger's: no purge_step
    wandb = {"project": cfg.project, "offline": cfg.wandb_mode != "online"}
    return get_logger("wandb", str(out_dir), run_name, wandb_kwargs=wandb)


def _resumable_tensorboard_logger(out_dir: Path, resumed_at: int | None):
    from torchrl.record.loggers import TensorboardLogger

    class ResumableTensorboardLogger(TensorboardLogger):
        # Workaround: TorchRL 0.15's TensorboardLogger builds its SummaryWriter without
        # purge_step. With purge_step = checkpoint frame + 1, TensorBoard hides every event
        # at a later step written by the attempt that stopped (a SIGKILL, a node failure),
        # so a resumed run's curves have each step once.
        def _create_experiment(self):
            from torch.utils.tensorboard import SummaryWriter

            purge = None if resumed_at is None else resumed_at + 1
            return SummaryWriter(
                log_dir=os.path.join(self.log_dir, self.exp_name), purge_step=purge
            )

    return ResumableTensorboardLogger(exp_name="tensorboard", log_dir=str(out_dir))
