"""What a run's log file and CSV logs hold: rl4eng.run.logs."""

from __future__ import annotations

import io
import logging

from rl4eng.run.logs import CSV_HEADER, _LineTee, csv_logger, quiet_torchrl


class Records(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.lines: list[tuple[str, str]] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append((record.levelname, record.getMessage()))


def test_the_tee_writes_everything_and_logs_each_line_once():
    real, records = io.StringIO(), Records()
    tee = _LineTee(real, [records], logging.INFO)
    tee.write("bar  10%\rbar  50%\rbar 100%")  # a progress bar redrawing itself
    tee.write("\nrun folder: x\n\nrl4eng: error: bad\n")
    tee.write("a.py:3: UserWarning: careful\nleft")
    tee.close_line()
    assert real.getvalue().startswith("bar  10%\rbar  50%\rbar 100%\nrun folder: x")
    assert records.lines == [
        ("INFO", "bar 100%"),
        ("INFO", "run folder: x"),
        ("ERROR", "rl4eng: error: bad"),
        ("WARNING", "a.py:3: UserWarning: careful"),
        ("INFO", "left"),
    ]


def test_csv_logs_have_a_header_and_resume_keeps_it(tmp_path):
    from rl4eng.run.logs import truncate_csv_logs

    logger = csv_logger(tmp_path)
    for frames in (0, 100, 200):
        logger.log_scalar("eval/score", frames / 200, step=frames)
    path = tmp_path / "logs" / "scalars" / "eval" / "score.csv"
    assert path.read_text().splitlines() == [CSV_HEADER, "0,0.0", "100,0.5", "200,1.0"]
    truncate_csv_logs(tmp_path, 100)  # resumed from a checkpoint at frame 100
    assert path.read_text().splitlines() == [CSV_HEADER, "0,0.0", "100,0.5"]
    again = csv_logger(tmp_path)  # the resumed run appends, without a second header
    again.log_scalar("eval/score", 0.75, step=150)
    assert path.read_text().splitlines() == [CSV_HEADER, "0,0.0", "100,0.5", "150,0.75"]


def test_torchrl_keeps_to_warnings():
    quiet_torchrl()
    assert logging.getLogger("torchrl").getEffectiveLevel() == logging.WARNING
