"""An algorithm from outside the package (``tests/ext_algo.py``), registered with one call.

It declares continuous actions only: the pairing code (``rl4eng.agents.fits``) trains it on
every plant with continuous actions, where it is judged beside the baselines and the optimum,
and every command refuses it on the others with one line naming the algorithms that fit.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
import sys

import pytest
from conftest import assert_one_line_error

from rl4eng import train as train_cli
from rl4eng.agents import AGENTS, AlgoConfig, fits, register_agent
from rl4eng.plants import PLANTS

TINY = [
    "algo.total_frames=512",
    "eval.episodes=5",
    "periodic_eval_episodes=2",
    "progress=false",
    "eval.plots=false",
]


@pytest.fixture
def ext_algo():
    """Import tests/ext_algo.py (its one ``register_agent`` call); unregister it afterwards."""
    known = dict(AGENTS)
    sys.modules.pop("ext_algo", None)
    module = importlib.import_module("ext_algo")
    yield module
    AGENTS.clear()
    AGENTS.update(known)
    # Its config group entries too: a later test's `algo=` choices are the package's again.
    from hydra.core.config_store import ConfigStore

    group = ConfigStore.instance().repo.get("algo", {})
    for entry in ("linear_gaussian.yaml", "linear_gaussian_schema.yaml"):
        group.pop(entry, None)


def test_one_call_registers_it_and_pairing_reads_its_action_space(ext_algo):
    assert AGENTS["linear_gaussian"] == (
        ext_algo.LinearGaussianAgent,
        ext_algo.LinearGaussianConfig,
    )
    allowed = {plant for plant in PLANTS if fits("linear_gaussian", plant)}
    assert allowed == {"tank", "tank_varying"}  # the plants with continuous actions
    assert all(fits("ppo", plant) for plant in PLANTS)
    assert all(fits("dqn", plant) for plant in PLANTS)  # each has discrete actions, or a mode
    from rl4eng.bench.speed import default_pairs

    pairs = default_pairs()
    assert ("tank", "linear_gaussian") in pairs and ("battery", "linear_gaussian") not in pairs


def test_a_second_algorithm_of_that_name_is_refused(ext_algo):
    class Other(ext_algo.LinearGaussianAgent):
        pass

    with pytest.raises(ValueError, match="'linear_gaussian' is registered already"):
        register_agent(Other, ext_algo.LinearGaussianConfig)
    with pytest.raises(ValueError, match="its config's `name` default is ''"):
        register_agent(type("Nameless", (ext_algo.LinearGaussianAgent,), {"name": "x"}), AlgoConfig)


def test_its_settings_declare_their_ranges_on_their_fields(ext_algo):
    from rl4eng.agents import base
    from rl4eng.agents.ppo import PPOConfig
    from rl4eng.errors import ConfigError

    with pytest.raises(ConfigError, match=r"^algo.std=0.0 is invalid: it must be > 0$"):
        ext_algo.LinearGaussianConfig(std=0.0)
    with pytest.raises(ConfigError, match=r"^algo.num_envs=0 is invalid: it must be > 0$"):
        ext_algo.LinearGaussianConfig(num_envs=0)  # the shared fields' own declarations
    assert not hasattr(base, "SETTING_RANGES")  # no table keyed by name across algorithms
    ranges = {f.name: f.metadata.get("range") for f in dataclasses.fields(PPOConfig)}
    assert ranges["lr"] == "> 0" and ranges["gae_lambda"] == "in [0, 1]"


@pytest.mark.slow
@pytest.mark.parametrize("plant", sorted(PLANTS))
def test_it_trains_where_its_actions_fit_and_is_refused_elsewhere(
    plant, ext_algo, tmp_path, run_main, capsys
):
    out = tmp_path / "run"
    args = [f"env={plant}", "algo=linear_gaussian", *TINY, f"hydra.run.dir={out}"]
    capsys.readouterr()
    code = run_main(train_cli.main, "rl4eng.train", args)
    err = capsys.readouterr().err
    if fits("linear_gaussian", plant):
        assert code == 0, err
        results = json.loads((out / "results.json").read_text())
        assert results["algo"] == "linear_gaussian"
        # judged like any agent: beside the reference and the optimum, with a finite score
        policies = results["policies"]
        assert {"linear_gaussian", "optimal", results["reference"]} <= set(policies)
        assert len(policies["linear_gaussian"]["returns"]) == 5
        assert math.isfinite(policies["linear_gaussian"]["score"])
    else:
        assert code == 2
        assert_one_line_error(err, "linear_gaussian needs continuous actions", "algo=ppo")
        assert not out.exists()
