"""The plugin path says what to do: unknown plants name the plugin mechanisms, ``--help`` names
only configs that exist and the docs the plant's author wrote, suggestions name only options the
plant has, and a plant's own ``config_dir`` is on Hydra's search path without ``hydra.searchpath``.
"""

from __future__ import annotations

import importlib
import sys

import pytest
from conftest import assert_one_line_error

from rl4eng.agents.base import action_space_error
from rl4eng.agents.dqn import DQNAgent
from rl4eng.agents.ppo import PPOAgent
from rl4eng.help import help_text
from rl4eng.plants import PLANTS, get_plant


@pytest.fixture
def shelf():
    """tests/ext_shelf.py registered (and the carriage it builds on); unregistered afterwards."""
    known = dict(PLANTS)
    for module in ("ext_plant", "ext_shelf"):
        sys.modules.pop(module, None)
    module = importlib.import_module("ext_shelf")
    yield module
    PLANTS.clear()
    PLANTS.update(known)


def test_an_unknown_env_names_the_plugin_mechanisms(in_process_cli, tmp_path):
    code, _, err = in_process_cli("train", ["env=heated_room", f"hydra.run.dir={tmp_path / 'r'}"])
    assert code == 2
    assert_one_line_error(err, "'env/heated_room'", "RL4ENG_PLUGINS", "entry point")
    with pytest.raises(ValueError, match="RL4ENG_PLUGINS.*entry point"):
        get_plant("heated_room")


def test_help_names_an_env_algo_file_only_where_one_exists(shelf):
    text = help_text("config", ["env=shelf", "algo=dqn"])
    assert "env_algo/shelf_dqn.yaml" in text and "no env_algo/shelf_dqn.yaml" in text
    assert "conf/env_algo/shelf_dqn.yaml" not in text
    shipped = help_text("config", ["env=tank", "algo=ppo"])
    assert "tuned settings apply by themselves: conf/env_algo/tank_ppo.yaml" in shipped


def test_a_plants_config_dir_is_on_the_search_path_without_hydra_searchpath(shelf):
    text = help_text("config", ["env=shelf", "algo=ppo"])
    own = shelf.ShelfPlant.config_dir / "env_algo" / "shelf_ppo.yaml"
    assert f"tuned settings apply by themselves: {own.resolve()}" in text
    assert "algo.steps_per_batch: int | None = 16" in text  # the plant's file applied


def test_constructor_docs_written_in_init_reach_help(shelf):
    text = help_text("config", ["env=shelf", "algo=ppo"])
    lines = text.splitlines()
    at = lines.index(next(line for line in lines if line.startswith("  env.n_slots:")))
    assert "positions on the shelf rail" in lines[at + 1]
    assert any("the slot the carriage must hold" in line for line in lines)


class _Heater:
    """A plant with continuous actions and no ``action_mode``."""

    name = "heated_room"

    def __init__(self, *, max_power: float = 2.0) -> None:
        self.max_power = max_power


def test_suggestions_name_only_options_the_plant_has():
    line = action_space_error(DQNAgent, _Heater, discrete=False)
    assert "action_mode" not in line
    assert "dqn needs discrete actions" in line and "algo=ppo" in line
    from rl4eng.plants.tank import TankLevelEnv

    tank = action_space_error(DQNAgent, TankLevelEnv, discrete=False)
    assert "env.action_mode=discrete" in tank  # the tank has one
    assert PPOAgent.supports(discrete=True) and PPOAgent.supports(discrete=False)
