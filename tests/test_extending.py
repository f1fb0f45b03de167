"""A plant from outside the package: one registration, and every command works on it.

``tests/ext_plant.py`` defines a carriage-positioning plant (env, baselines, exact optimum,
metric, figure, Gymnasium id) the way a user would, with no edit inside ``rl4eng/``. Importing it
registers it; these tests then train every algorithm its action space allows, evaluate, report,
and make it with Gymnasium. The registration is undone afterwards, so the registry walks of the
other test modules see only the built-in plants.
"""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from rl4eng import evaluate as ev_cli
from rl4eng import report as rep
from rl4eng import train as train_cli
from rl4eng.agents import AGENTS, fits
from rl4eng.plants import PLANTS

TESTS = Path(__file__).resolve().parent
FAST = ["progress=false", "eval.episodes=20", "periodic_eval_episodes=5"]


@pytest.fixture(scope="module")
def carriage():
    sys.path.insert(0, str(TESTS))
    try:
        module = importlib.import_module("ext_plant")
        yield module
    finally:
        from hydra.core.config_store import ConfigStore

        PLANTS.pop("carriage", None)
        group = ConfigStore.instance().repo.get("env", {})
        for name in ("carriage.yaml", "carriage_schema.yaml"):
            group.pop(name, None)  # the configs register_configs stored for it
        sys.modules.pop("ext_plant", None)
        sys.path.remove(str(TESTS))


@pytest.fixture(scope="module")
def trained(carriage, tmp_path_factory):
    """One short run per algorithm (all three handle the carriage's discrete actions)."""
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.hydra_config import HydraConfig

    root = tmp_path_factory.mktemp("carriage")
    runs = {}
    for algo in [a for a in AGENTS if fits(a, "carriage")]:
        folder = root / algo
        sys_argv = sys.argv
        sys.argv = [
            "rl4eng.train",
            "env=carriage",
            f"algo={algo}",
            "algo.total_frames=4096",
            "algo.eval_interval=2048",
            f"hydra.run.dir={folder}",
            *FAST,
        ]
        try:
            train_cli.main()
        except SystemExit as exc:
            assert exc.code in (0, None), exc.code
        finally:
            sys.argv = sys_argv
            HydraConfig.instance().cfg = None
            GlobalHydra.instance().clear()
        runs[algo] = folder
    return runs


@pytest.mark.slow
def test_every_algorithm_trains_on_the_new_plant(trained):
    for algo, folder in trained.items():
        results = json.loads((folder / "results.json").read_text())
        assert results["env"] == "carriage" and results["algo"] == algo
        assert results["plant"]["metrics"][0]["key"] == "final_error"
        policies = results["policies"]
        assert {"hold_still", "random", "optimal", algo} <= set(policies)
        assert policies["hold_still"]["score"] == 0.0 and policies["optimal"]["score"] == 1.0
        # The exact optimum is a bound on every policy's mean return.
        best = policies["optimal"]["return_mean"]
        assert all(p["return_mean"] <= best + 1e-9 for p in policies.values())
        assert (folder / "trajectories.png").stat().st_size > 1000
        assert "final error (slots)" in (folder / "comparison.md").read_text()


@pytest.mark.slow
def test_evaluate_a_saved_agent_on_a_changed_plant(trained, tmp_path, run_main, capsys):
    out = tmp_path / "judged"
    args = [f"checkpoint={trained['dqn']}", "env.target=3", "eval.episodes=10"]
    assert run_main(ev_cli.main, "rl4eng.evaluate", [*args, f"hydra.run.dir={out}"]) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["env_changed"] == {"target": [7, 3]}
    assert results["train_env_params"]["target"] == 7 and results["env_params"]["target"] == 3
    assert "differs from training" in capsys.readouterr().out


@pytest.mark.slow
def test_the_report_reads_the_declaration(trained, tmp_path):
    report = rep.load_report([str(p) for p in trained.values()])
    (group,) = report.groups
    assert group.env == "carriage" and group.reference == "hold_still"
    assert "final error (slots)" in rep.group_table(group)
    written = rep.write_report(report, tmp_path)
    assert any(p.name == "report.md" for p in written)


def test_gymnasium_makes_the_new_plant(carriage):
    gymnasium = pytest.importorskip("gymnasium")
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make("ext/Carriage-v0", target=2)
    check_env(env.unwrapped)
    obs, info = env.reset(seed=0)
    assert obs.shape == (2,) and 0 <= info["slot"] < 11


@pytest.mark.slow
def test_a_plugin_module_registers_the_plant_in_a_new_process(tmp_path):
    env = {**os.environ, "RL4ENG_PLUGINS": "ext_plant", "PYTHONPATH": str(TESTS)}
    out = tmp_path / "baselines"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "rl4eng.evaluate",
            "env=carriage",
            "eval.episodes=5",
            "eval.plots=false",
            f"hydra.run.dir={out}",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert json.loads((out / "results.json").read_text())["policies"]["optimal"]["score"] == 1.0
