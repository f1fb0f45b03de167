"""Answers that come early and in one line: outputs checked before the work, broken plugins,
a checkpoint judged as another plant, a crafted pickle, a killed resource tracker, and a
continuous tank whose discrete flow rates it never uses.
"""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import assert_one_line_error
from helpers import subprocess_env

from rl4eng import report as rep
from rl4eng.bench import speed
from rl4eng.errors import ConfigError, PluginError
from rl4eng.plants import make_env, registry
from rl4eng.report import cli as report_cli
from rl4eng.run.checkpoint import CHECKPOINT_NAME, load_checkpoint, save_checkpoint

#: a folder no process can write into, root included (mkdir there fails).
READ_ONLY = Path("/proc/rl4eng-test")


def no_work(*args, **kwargs):
    raise AssertionError("the benchmark started its work before checking --out")


# ------------------------------------------------------------------ outputs checked before the work
@pytest.mark.parametrize("where", ["read_only", "folder", "under_a_file"])
def test_bench_speed_refuses_an_unwritable_out_before_measuring(
    tmp_path, monkeypatch, capsys, where
):
    monkeypatch.setattr(speed, "_measure_envs", no_work)
    monkeypatch.setattr(speed, "_measure_training", no_work)
    (tmp_path / "a_file").write_text("x")
    out = {
        "read_only": READ_ONLY / "speed.json",
        "folder": tmp_path,
        "under_a_file": tmp_path / "a_file" / "speed.json",
    }[where]
    assert speed.main(["--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert_one_line_error(err, "--out", str(out))


@pytest.mark.parametrize("where", ["read_only", "a_file"])
def test_report_refuses_an_unwritable_out_before_reading(tmp_path, monkeypatch, capsys, where):
    monkeypatch.setattr(report_cli, "load_report", no_work)
    (tmp_path / "a_file").write_text("x")
    out = READ_ONLY / "report" if where == "read_only" else tmp_path / "a_file"
    assert rep.main([str(tmp_path), "--out", str(out)]) == 2
    assert_one_line_error(capsys.readouterr().err, "--out", str(out))
    assert (tmp_path / "a_file").read_text() == "x"


# ------------------------------------------------------------------ plugins
@pytest.fixture
def plugins(monkeypatch, tmp_path):
    """Load ``RL4ENG_PLUGINS=<modules>`` again, from modules written into ``tmp_path``."""
    monkeypatch.syspath_prepend(str(tmp_path))
    known = dict(registry.PLANTS)

    def load(source: dict[str, str], names: str) -> None:
        for module, text in source.items():
            (tmp_path / f"{module}.py").write_text(text)
            sys.modules.pop(module, None)
        monkeypatch.setenv("RL4ENG_PLUGINS", names)
        monkeypatch.setattr(registry, "_loaded", False)
        registry.load_plugins()

    yield load
    registry.PLANTS.clear()
    registry.PLANTS.update(known)


TWICE = """
from rl4eng.plants import Plant, register_plant
from rl4eng.plants.tank import TankLevelEnv


class AnotherTank(Plant):
    name = "tank"
    env_cls = TankLevelEnv
    reference = "pid"


register_plant(AnotherTank)
"""


@pytest.mark.parametrize(
    ("source", "named"),
    [
        ({}, ["'no_such_plugin_module'", "cannot be imported", "RL4ENG_PLUGINS or PYTHONPATH"]),
        ({"no_such_plugin_module": "raise RuntimeError('boom')\n"}, ["RuntimeError", "boom"]),
        ({"no_such_plugin_module": "def broken(:\n"}, ["syntax error", ":1"]),
        ({"no_such_plugin_module": TWICE}, ["'tank' is registered already", ".py:12"]),
        ({"no_such_plugin_module": "import no_such_dependency_x\n"}, ["no_such_dependency_x"]),
    ],
    ids=["missing", "raises", "syntax_error", "name_registered_twice", "missing_dependency"],
)
def test_a_broken_plugin_is_one_line_naming_it(plugins, source, named):
    with pytest.raises(PluginError) as caught:
        plugins(source, "no_such_plugin_module")
    message = str(caught.value)
    assert "\n" not in message
    assert "RL4ENG_PLUGINS names 'no_such_plugin_module'" in message
    for part in named:
        assert part in message, (part, message)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("plugin", "command", "named"),
    [
        ("broken_plugin_x", ["rl4eng.train", "env=tank"], "registered already"),
        ("broken_plugin_x", ["rl4eng.evaluate", "env=tank"], "registered already"),
        ("no_such_plugin_x", ["rl4eng.train", "env=tank"], "cannot be imported"),
    ],
)
def test_a_command_with_a_broken_plugin_says_one_line_and_exits_2(tmp_path, plugin, command, named):
    (tmp_path / "broken_plugin_x.py").write_text(TWICE)
    proc = subprocess.run(
        [sys.executable, "-m", *command],
        cwd=tmp_path,
        env={
            **subprocess_env(),
            "RL4ENG_PLUGINS": plugin,
            "PYTHONPATH": os.pathsep.join([str(tmp_path), *sys.path]),
        },
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 2, proc.stderr
    assert_one_line_error(proc.stderr, plugin, named)
    assert not (tmp_path / "outputs").exists()


# ------------------------------------------------------------------ checkpoints
def fake_checkpoint(folder: Path, env: str) -> Path:
    """What ``prepare_checkpoint`` reads of a run: its plant and algorithm."""
    payload = {
        "agent": {},
        "extra": {},
        "algo": "dqn",
        "config": {"env": {"name": env}, "algo": {"name": "dqn"}, "seed": 0, "tune_seed": 1},
        "env_config": {"name": env},
        "train": {"frames": 0},
    }
    return save_checkpoint(folder / CHECKPOINT_NAME, payload)


def test_evaluate_a_battery_agent_as_the_tank_says_it_is_a_battery_agent(tmp_path, in_process_cli):
    path = fake_checkpoint(tmp_path / "run", "battery")
    out = tmp_path / "e"
    code, _, err = in_process_cli(
        "evaluate", [f"checkpoint={path}", "env.name=tank", f"hydra.run.dir={out}"]
    )
    assert code == 2
    assert_one_line_error(err, "is a battery agent", "env.name=tank")
    assert not out.exists()


class _CreatesAFile:
    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


@pytest.mark.parametrize("kind", ["plain_pickle", "blocked_module"])
def test_a_pickle_holding_code_is_called_so_not_corrupt(tmp_path, kind):
    target = tmp_path / "created"
    path = tmp_path / "evil.pt"
    if kind == "plain_pickle":  # no torch.save archive: refused before reaching the call
        path.write_bytes(pickle.dumps({"agent": _CreatesAFile(target)}, protocol=4))
    else:  # a module the weights-only reader blocks outright
        import torch

        torch.save({"agent": {}, "x": os.system}, path)
    with pytest.raises(ConfigError) as caught:
        load_checkpoint(path)
    message = str(caught.value)
    assert "loading it would run code" in message and "not a checkpoint rl4eng wrote" in message
    assert "corrupt" not in message
    assert not target.exists()


# ------------------------------------------------------------------ the continuous varying tank
def test_a_continuous_tank_takes_a_max_inflow_below_the_unused_flow_rates():
    env = make_env("tank_varying", max_inflow=1.8)
    assert float(env.action_spec.space.high.max()) == pytest.approx(1.8)
    with pytest.raises(ValueError, match=r"flow_rates\[i\]=2.0 is out of range"):
        make_env("tank_varying", max_inflow=1.8, action_mode="discrete")


# ------------------------------------------------------------------ a killed resource tracker
#: kills this process's resource tracker, then needs it again (what a sweep's next job does).
_KILL_THE_TRACKER = """
import multiprocessing, os, signal, sys, time
from multiprocessing import resource_tracker
if sys.argv[1] == "quiet":
    from rl4eng.launcher import _quiet_resource_tracker
    _quiet_resource_tracker()
resource_tracker.ensure_running()
os.kill(resource_tracker._resource_tracker._pid, signal.SIGKILL)
time.sleep(0.5)
semaphore = multiprocessing.get_context("spawn").Semaphore()
del semaphore
print("done")
"""


@pytest.mark.parametrize("mode", ["loud", "quiet"])
def test_a_killed_resource_tracker_leaves_the_sweep_quiet(tmp_path, mode):
    """The launcher and its workers restart a killed tracker without a word (Python warns)."""
    script = tmp_path / "kill_tracker.py"
    script.write_text(_KILL_THE_TRACKER)
    proc = subprocess.run(
        [sys.executable, str(script), mode],
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0 and proc.stdout.strip() == "done", proc.stderr
    if mode == "loud":  # the control: without the launcher's hook Python does warn
        assert "process died unexpectedly" in proc.stderr, proc.stderr
    else:
        assert proc.stderr == "", proc.stderr


_THE_LAUNCHER_RESTARTS_IT = """
import os, signal, time
from multiprocessing import resource_tracker
from pathlib import Path
from rl4eng.launcher import _Pool
resource_tracker.ensure_running()
os.kill(resource_tracker._resource_tracker._pid, signal.SIGKILL)
time.sleep(0.5)
pool = _Pool(launcher=None, size=1, sweep_dir=Path("."))
assert pool._tracker_checked(lambda: "started") == "started"
print("restarted" if pool.tracker_restarted else "not noted")
"""


def test_the_launcher_restarts_a_killed_tracker_and_notes_it(tmp_path):
    script = tmp_path / "restart_tracker.py"
    script.write_text(_THE_LAUNCHER_RESTARTS_IT)
    proc = subprocess.run(
        [sys.executable, str(script)],
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0 and proc.stdout.strip() == "restarted", proc.stderr
    assert proc.stderr == "", proc.stderr
