"""The model registry: algorithms take their network by name; old checkpoints' flags still load."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import pytest
import torch
from omegaconf import OmegaConf
from torch import nn

from rl4eng.agents import build_agent, make_agent
from rl4eng.agents.dqn import DQNConfig
from rl4eng.agents.ppo import PPOConfig
from rl4eng.errors import ConfigError
from rl4eng.models import (
    MODELS,
    ActorCriticModel,
    MLPActorCritic,
    QNetworkModel,
    register_model,
)
from rl4eng.models.legacy import LEGACY_VERSION, upgrade_algo_config
from rl4eng.plants import build_env
from rl4eng.plants.battery.env import BatteryEnv
from rl4eng.plants.battery_market.models import TerminalValueTD
from rl4eng.plants.tank_varying.models import FeedforwardLocation
from rl4eng.run.checkpoint import load_checkpoint, restore_agent

#: one torch thread per module (tests/conftest.py): the cores are shared.
pytestmark = pytest.mark.usefixtures("one_thread")


@dataclasses.dataclass
class LinearQ(QNetworkModel):
    """A model from outside the package: one linear layer, its bias set by a setting."""

    name: ClassVar[str] = "test_linear"
    #: every action value's bias.
    bias: float = 0.0

    def build(self, env, algo, *, device) -> nn.Module:
        layer = nn.Linear(env.observation_spec["observation"].shape[-1], env.n_actions)
        nn.init.zeros_(layer.weight)
        nn.init.constant_(layer.bias, self.bias)
        return layer


@dataclasses.dataclass
class ZeroCritic(MLPActorCritic):
    """An actor-critic from outside the package: the generic actor, a critic that says 0."""

    name: ClassVar[str] = "test_zero_critic"

    def critic(self, env, algo, *, device) -> nn.Module:
        layer = nn.Linear(env.observation_spec["observation"].shape[-1], 1)
        nn.init.zeros_(layer.weight)
        nn.init.zeros_(layer.bias)
        return layer


@pytest.fixture
def outside_models():
    """``LinearQ`` and ``ZeroCritic`` registered with one call each, removed afterwards."""
    register_model(LinearQ)
    register_model(ZeroCritic)
    yield
    del MODELS[QNetworkModel.kind][LinearQ.name]
    del MODELS[ActorCriticModel.kind][ZeroCritic.name]


def test_a_model_registered_from_outside_is_the_network_dqn_and_ppo_learn_with(outside_models):
    env = BatteryEnv(batch_size=4, seed=0)
    cfg = DQNConfig(model="test_linear", model_kwargs={"bias": 2.5}, buffer_size=16)
    agent = make_agent("dqn", env, cfg)
    # behind the observation's calibrated standardisation (rl4eng/agents/normalize.py)
    assert isinstance(agent.eval_policy.module[0].module[-1], nn.Linear)
    values = agent.eval_policy(env.reset())["action_value"]
    torch.testing.assert_close(values, torch.full((4, 3), 2.5))
    with pytest.raises(ConfigError, match="its settings are bias"):
        DQNConfig(model="test_linear", model_kwargs={"weight": 1.0})
    # the kinds are apart: a Q-network is no actor-critic
    with pytest.raises(
        ConfigError, match="algo.model=test_linear is not one of the actor_critic models"
    ):
        PPOConfig(model="test_linear")
    ppo = make_agent("ppo", env, PPOConfig(model="test_zero_critic"))
    assert isinstance(ppo.critic.module[-1], nn.Linear)
    assert ppo.critic(env.reset())["state_value"].abs().max() == 0


def test_the_default_models_are_the_generic_mlps():
    assert DQNConfig().model == "mlp" and PPOConfig().model == "mlp"
    assert set(MODELS[QNetworkModel.kind]) >= {"mlp", "dueling", "afterstate", "afterstate_plan"}
    assert set(MODELS[ActorCriticModel.kind]) >= {"mlp", "feedforward"}


def test_a_models_settings_are_typed_and_checked_with_the_config():
    cfg = DQNConfig(model="afterstate_plan", model_kwargs={"hours": "12", "terminal_td": "true"})
    model = cfg.network_model()
    assert model.hours == 12 and model.terminal_td is True and model.segments == 0
    with pytest.raises(ConfigError, match="algo.model_kwargs.hours of algo.model=afterstate_plan"):
        DQNConfig(model="afterstate_plan", model_kwargs={"hours": "soon"})


# ------------------------------------------------------------------ rl4eng 0.1.0's flags
@pytest.mark.parametrize(
    ("old", "model", "settings"),
    [
        ({"dueling": False, "afterstate": False}, "mlp", {}),
        ({"dueling": True, "afterstate": False}, "dueling", {}),
        ({"afterstate": True, "afterstate_segments": 10}, "afterstate", {"segments": 10}),
        (
            {
                "afterstate": True,
                "afterstate_plan": True,
                "afterstate_plan_hours": 23,
                "afterstate_plan_terminal_td": True,
                "afterstate_plan_correction": False,
            },
            "afterstate_plan",
            {"segments": 0, "hours": 23, "terminal_td": True},
        ),
        ({"feedforward": True, "obs_norm": False}, "feedforward", {"feedback": "free"}),
        (
            {"feedforward": True, "error_gain_feedback": True, "corrective_gain": False},
            "feedforward",
            {"feedback": "error_gain"},
        ),
        (
            {"feedforward": True, "error_gain_feedback": True, "corrective_gain": True},
            "feedforward",
            {"feedback": "corrective_gain"},
        ),
    ],
)
def test_old_network_flags_become_the_model_they_chose(old, model, settings):
    new = upgrade_algo_config({"name": "dqn", "gamma": 0.9, **old})
    # and what 0.1.0 did where today's defaults calibrate: no standardisation, no reward scale
    assert new == {
        "name": "dqn",
        "gamma": 0.9,
        "model": model,
        "model_kwargs": settings,
        "obs_norm": False,
        "reward_scale": 1.0,
    }
    assert upgrade_algo_config(new) is new  # today's config is left as it is


@pytest.mark.parametrize(
    ("option", "value"),
    [
        ("afterstate_plan_correction", True),
        ("obs_norm", True),
        ("initial_action_std", 0.3),
        ("state_independent_std", True),
        ("reward_scale", 0.1),
    ],
)
def test_a_removed_option_that_was_on_is_refused_naming_the_version(option, value):
    with pytest.raises(ConfigError, match=f"algo.{option}={value}, an option removed after") as e:
        upgrade_algo_config({"name": "ppo", option: value}, source="checkpoint 'x.pt'")
    assert f"rl4eng {LEGACY_VERSION}" in str(e.value) and "\n" not in str(e.value)


def _legacy_payload(agent, algo: dict, env_cfg: dict) -> dict:
    """What a checkpoint of rl4eng 0.1.0 held for ``agent``: its flags, the network's alias."""
    state = agent.state_dict()
    if isinstance(
        getattr(agent, "auxiliary", None), TerminalValueTD
    ):  # 0.1.0 kept the network a second time
        network = agent.auxiliary.network.state_dict()
        state.update({f"terminal_network.{key}": value for key, value in network.items()})
    return {
        "agent": state,
        "extra": agent.extra_state(),
        "config": {"env": env_cfg, "algo": algo, "seed": 0},
        "env_config": env_cfg,
        "env": env_cfg["name"],
        "algo": algo["name"],
    }


@pytest.mark.parametrize(
    ("env_cfg", "flags", "model", "settings"),
    [
        pytest.param(  # the market's prices and the plan's lattice: a few seconds
            {"name": "battery_market", "reward": "savings", "price_info": "day_ahead"},
            {"afterstate": True, "afterstate_plan": True, "afterstate_plan_terminal_td": True},
            "afterstate_plan",
            {"terminal_td": True},
            marks=pytest.mark.slow,
        ),
        (
            {"name": "tank_varying", "observer": True},
            {"feedforward": True, "error_gain_feedback": True, "corrective_gain": True},
            "feedforward",
            {"feedback": "corrective_gain"},
        ),
    ],
    ids=["plan-dqn", "feedforward-ppo"],
)
def test_a_checkpoint_of_rl4eng_0_1_0_loads_into_the_model_its_flags_chose(
    tmp_path, env_cfg, flags, model, settings
):
    algo_name = "dqn" if "afterstate" in flags else "ppo"
    schema = DQNConfig if algo_name == "dqn" else PPOConfig
    # as 0.1.0 trained: the observation and rewards in the plant's units
    cfg = schema(
        hidden=[8], model=model, model_kwargs=settings, num_envs=2, obs_norm=False, reward_scale=1.0
    )
    env = build_env(env_cfg, batch_size=2, seed=0)
    torch.manual_seed(0)
    trained = make_agent(algo_name, env, cfg)
    with torch.no_grad():
        for parameter in trained.parameters():
            parameter.add_(0.01 * torch.randn_like(parameter))
    algo = dataclasses.asdict(cfg)
    del algo["model"], algo["model_kwargs"]
    algo.update(flags)
    torch.save(_legacy_payload(trained, algo, env_cfg), tmp_path / "checkpoint.pt")
    payload = load_checkpoint(tmp_path / "checkpoint.pt")
    assert payload["config"]["algo"]["model"] == model
    torch.manual_seed(1)  # other initial weights: they must come from the checkpoint
    agent, _ = build_agent(OmegaConf.create(payload["config"]), OmegaConf.create(env_cfg))
    restore_agent(agent, payload)
    reference = dict(trained.state_dict())
    assert agent.state_dict().keys() == reference.keys()
    for key, value in agent.state_dict().items():
        assert torch.equal(value, reference[key]), key
    if model == "feedforward":
        assert isinstance(agent.eval_policy.module[0].module, FeedforwardLocation)
        assert agent.eval_policy.module[0].module.corrective


def test_a_checkpoint_from_before_keep_best_goes_on_judging_its_last_policy(tmp_path):
    env_cfg = {"name": "battery"}
    env = build_env(env_cfg, batch_size=1, seed=0)
    cfg = PPOConfig(hidden=[8], num_envs=1)
    agent = make_agent("ppo", env, cfg)
    algo = dataclasses.asdict(cfg)
    for saved, read in (({}, False), ({"keep_best": None}, None), ({"keep_best": True}, True)):
        older = {k: v for k, v in algo.items() if k != "keep_best"} | saved
        torch.save(_legacy_payload(agent, older, env_cfg), tmp_path / "checkpoint.pt")
        assert load_checkpoint(tmp_path / "checkpoint.pt")["config"]["algo"]["keep_best"] is read


def test_a_dqn_checkpoint_from_before_controller_cap_keeps_its_reward_factor(tmp_path):
    env_cfg = {"name": "battery"}
    env = build_env(env_cfg, batch_size=1, seed=0)
    cfg = DQNConfig(hidden=[8], num_envs=1, batch_size=4, buffer_size=8)
    agent = make_agent("dqn", env, cfg)
    algo = dataclasses.asdict(cfg)
    for saved, read in (({}, 100.0), ({"controller_cap": 6.0}, 6.0)):
        older = {k: v for k, v in algo.items() if k != "controller_cap"} | saved
        torch.save(_legacy_payload(agent, older, env_cfg), tmp_path / "checkpoint.pt")
        loaded = load_checkpoint(tmp_path / "checkpoint.pt")["config"]["algo"]
        assert loaded["controller_cap"] == read


def test_a_checkpoint_with_a_removed_option_on_is_one_line_naming_the_version(tmp_path):
    env_cfg = {"name": "battery"}
    env = build_env(env_cfg, batch_size=1, seed=0)
    agent = make_agent("ppo", env, PPOConfig(hidden=[8]))
    algo = {**dataclasses.asdict(PPOConfig(hidden=[8])), "obs_norm": True}
    del algo["model"], algo["model_kwargs"]
    torch.save(_legacy_payload(agent, algo, env_cfg), tmp_path / "checkpoint.pt")
    with pytest.raises(ConfigError, match=r"was trained with algo.obs_norm=True") as e:
        load_checkpoint(tmp_path / "checkpoint.pt")
    assert f"rl4eng {LEGACY_VERSION}" in str(e.value) and "\n" not in str(e.value)
