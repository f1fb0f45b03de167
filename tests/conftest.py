"""Shared fixtures: one torch thread, running a command's ``main()`` in-process, its one-line errors."""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import pytest


def assert_one_line_error(err: str, *named: str) -> None:
    """``err`` is one ``rl4eng: error: ...`` line, no traceback, naming every part of ``named``."""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("rl4eng: error: "), err
    assert "Traceback" not in err
    for part in named:
        assert part in err, (part, err)


@pytest.fixture(scope="session", autouse=True)
def sb3_logs_in_tmp(tmp_path_factory):
    """SB3's learn() in a test (as a user calls it) makes an empty ``SB3-<date>`` folder for its
    default logger: in the session's temporary folder, not the machine's /tmp."""
    import os

    previous = os.environ.get("SB3_LOGDIR")
    os.environ["SB3_LOGDIR"] = str(tmp_path_factory.mktemp("sb3_logs"))
    yield
    if previous is None:
        os.environ.pop("SB3_LOGDIR", None)
    else:
        os.environ["SB3_LOGDIR"] = previous


@pytest.fixture(scope="module")
def one_thread():
    """One torch thread for a module's tests (the CI machine's cores are shared); restored after.

    A module asks for it with ``pytestmark = pytest.mark.usefixtures("one_thread")``.
    """
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def run_main(monkeypatch):
    """Run a command's ``main()`` with ``sys.argv = [prog, *args]`` in this process.

    One subprocess per bad input would spend seconds importing torch each time; ``main()`` is
    what ``python -m`` runs. Returns the exit status (0 when ``main()`` returns). Should Hydra
    start, what it leaves behind (its config singleton, whose overrides later runs would read) is
    cleared after each call, and the log handlers it added at teardown.
    """
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.hydra_config import HydraConfig

    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level

    def run(main, prog: str, args: list[str]) -> int:
        monkeypatch.setattr(sys, "argv", [prog, *args])
        try:
            main()
        except SystemExit as exc:
            return exc.code
        finally:
            HydraConfig.instance().cfg = None
            GlobalHydra.instance().clear()
        return 0

    yield run
    for handler in [h for h in root.handlers if h not in handlers]:
        root.removeHandler(handler)
        handler.close()
    root.setLevel(level)


@pytest.fixture
def in_process_cli(run_main, capsys):
    """``python -m rl4eng.<module> ARGS`` as ``main()`` here: ``(status, stdout, stderr)``."""
    from rl4eng import evaluate as ev_cli
    from rl4eng import train as train_cli

    mains = {"train": train_cli.main, "evaluate": ev_cli.main}

    def run(module: str, args: list[str]) -> tuple[int, str, str]:
        capsys.readouterr()
        code = run_main(mains[module], f"rl4eng.{module}", args)
        out, err = capsys.readouterr()
        return code, out, err

    return run


@pytest.fixture(scope="session", autouse=True)
def the_docs_stay_as_they_are():
    """No test writes into the project's docs/ or README (the benchmarks write there for real).

    Tests that exercise the benchmarks' docs writing copy the pages under ``tmp_path`` first.
    """
    root = Path(__file__).resolve().parent.parent

    def snapshot() -> dict[str, bytes]:
        files = [root / "README.md", *(root / "docs").rglob("*")]
        return {str(f.relative_to(root)): f.read_bytes() for f in files if f.is_file()}

    before = snapshot()
    yield
    after = snapshot()
    changed = sorted(f for f in before.keys() | after.keys() if before.get(f) != after.get(f))
    assert not changed, f"a test wrote into the project's docs: {changed}"


@pytest.fixture
def fresh_cache():
    """An empty cache of the baselines shared by the runs of a process (rl4eng.run.shared),
    before and after the test: each test builds its plants' baselines itself."""
    from rl4eng.run import shared

    shared.clear()
    yield
    shared.clear()
