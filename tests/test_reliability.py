"""Nothing lost, nothing faked: one test per fault of issue 12, each failing on the code before.

Numbered as the issue: 1 a killed sweep worker, 2 a refused resume, 3 a reused run folder,
4 repeated seeds, 5 the report's folder, 6 a planted symlink, 7 a corrupted checkpoint, 8 input
that slipped through or failed late, 9 a signal swallowed during the imports, 10 file modes.
Most run ``main()`` in this process (see ``tests/conftest.py``); the signal and sweep cases run
real subprocesses and synchronise on events they can observe (a file, a line), never on sleeps.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest
from test_faults import TINY, nan_gradients_after

from rl4eng import evaluate as ev_cli
from rl4eng import train as train_cli


@pytest.fixture
def cli(run_main, capsys):
    """``python -m rl4eng.<module> ARGS`` as ``main()`` here: ``(status, stdout, stderr)``."""
    mains = {"train": train_cli.main, "evaluate": ev_cli.main}

    def run(module: str, args: list[str]) -> tuple[int, str, str]:
        capsys.readouterr()
        code = run_main(mains[module], f"rl4eng.{module}", args)
        out, err = capsys.readouterr()
        return code, out, err

    return run


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    try:
        yield 0o644
    finally:
        os.umask(old)


def mode(path: Path) -> int:
    return stat.S_IMODE(path.lstat().st_mode)


# ------------------------------------------------------------------ 6. a planted symlink
def test_a_symlink_planted_at_a_temporary_name_redirects_no_write(tmp_path, cli):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    run = tmp_path / "run"
    run.mkdir()
    (run / ".config.yaml.tmp").symlink_to(victim)
    code, _, err = cli("train", ["env=gridworld", "algo=qlearning", *TINY, f"hydra.run.dir={run}"])
    assert code == 0, err
    assert victim.read_text() == "precious\n"
    assert not (run / "config.yaml").is_symlink()
    assert "algo:" in (run / "config.yaml").read_text()

    # The CSV trim of a resume: a planted link at the old fixed name is never followed either.
    log = run / "logs" / "scalars" / "train" / "reward.csv"
    log.write_text("64,1.0\n128,2.0\n")
    (log.parent / ".reward.csv.tmp").symlink_to(victim)
    train_cli._truncate_csv_logs(run, 64)
    assert victim.read_text() == "precious\n"
    assert not log.is_symlink() and log.read_text() == "64,1.0\n"


# ------------------------------------------------------------------------ 10. file modes
def test_results_and_failure_records_get_the_umasks_mode(tmp_path, umask_022, monkeypatch, cli):
    ev_cli.write_json(tmp_path / "x.json", {"a": 1})
    assert mode(tmp_path / "x.json") == umask_022
    run = tmp_path / "run"
    code, _, err = cli("train", ["env=gridworld", "algo=qlearning", *TINY, f"hydra.run.dir={run}"])
    assert code == 0, err
    for name in ("results.json", "config.yaml", "checkpoint.pt", "comparison.md"):
        assert mode(run / name) == umask_022, name

    nan_gradients_after(monkeypatch, calls=1)
    failed = tmp_path / "failed"
    code, _, err = cli(
        "train",
        [
            "env=gridworld",
            "algo=ppo",
            "algo.num_envs=64",
            "algo.steps_per_batch=2",
            "algo.epochs=1",
            "algo.minibatch_size=128",
            "algo.max_grad_norm=1.0",
            *TINY,
            f"hydra.run.dir={failed}",
        ],
    )
    assert code == 1, err
    assert mode(failed / "failed.json") == umask_022
