"""DQN's opt-in options (the dueling model, n-step returns) and its models by name."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs.utils import step_mdp
from torchrl.modules import MLP
from torchrl.modules.models.models import DuelingMlpDQNet

from rl4eng.agents.base import IncompatibleEnv
from rl4eng.agents.dqn import DQNAgent, DQNConfig
from rl4eng.agents.normalize import NormalisedObservation
from rl4eng.errors import ConfigError
from rl4eng.plants.battery.env import BatteryEnv

#: one torch thread per module (tests/conftest.py): the cores are shared.
pytestmark = pytest.mark.usefixtures("one_thread")


def collected_batch(env, steps, seed=0):
    """A ``(num_envs, steps)`` batch of random actions, as the collector lays it out."""
    g = torch.Generator().manual_seed(seed)
    td = env.reset()
    out = []
    for _ in range(steps):
        td["action"] = torch.randint(0, 3, env.batch_size, generator=g)
        td = env.step(td)
        out.append(td.clone())
        td = step_mdp(td)
    return torch.stack(out, dim=1)


def test_defaults_are_the_plain_mlp_and_one_step_targets():
    env = BatteryEnv(batch_size=4, seed=0)
    agent = DQNAgent(env, DQNConfig(hidden=[16, 16], buffer_size=100), device="cpu")
    # The MLP behind the observation's calibrated standardisation (rl4eng/agents/normalize.py).
    norm, mlp = agent.eval_policy.module[0].module
    assert isinstance(norm, NormalisedObservation) and isinstance(mlp, MLP)
    assert agent.multi_step is None
    agent.remember(collected_batch(env, 3))
    assert "steps_to_next_obs" not in agent.replay_buffer[:]


def test_dueling_network_gives_one_value_per_action():
    env = BatteryEnv(batch_size=4, seed=0)
    cfg = DQNConfig(hidden=[16, 8], buffer_size=100, model="dueling")
    agent = DQNAgent(env, cfg, device="cpu")
    network = agent.eval_policy.module[0].module[-1]  # after the calibrated norm
    assert isinstance(network, DuelingMlpDQNet)
    td = agent.eval_policy(env.reset())
    assert td["action_value"].shape == (4, 3)


def test_n_step_targets_sum_the_discounted_rewards_and_bootstrap_with_gamma_to_the_n():
    env = BatteryEnv(batch_size=2, seed=1)
    gamma, n, steps = 0.9, 3, 6
    # The n-step returns in the plant's units (``reward_scale=1``: no scaled copy beside them).
    cfg = DQNConfig(hidden=[8], buffer_size=100, n_steps=n, gamma=gamma, reward_scale=1.0)
    agent = DQNAgent(env, cfg, device="cpu")
    batch = collected_batch(env, steps)
    agent.remember(batch)
    stored = agent.replay_buffer[:].reshape(2, steps)
    reward = batch["next", "reward"][..., 0]
    # the first transition of each plant looks n steps ahead ...
    expected = sum(gamma**k * reward[:, k] for k in range(n))
    torch.testing.assert_close(stored["next", "reward"][:, 0, 0], expected)
    assert torch.equal(stored["steps_to_next_obs"][:, 0].reshape(-1), torch.full((2,), n))
    assert torch.equal(stored["next", "observation"][:, 0], batch["next", "observation"][:, n - 1])
    # ... the last one of the batch only one (the batch ends there)
    assert torch.equal(
        stored["steps_to_next_obs"][:, -1].reshape(-1), torch.ones(2, dtype=torch.long)
    )
    # and the loss trains on them
    agent.cfg.learning_starts = 0
    out = agent.update(batch, frames=1000)
    assert torch.isfinite(torch.tensor(out["loss_td"]))


def test_afterstate_network_is_refused_where_the_plant_has_none():
    with pytest.raises(IncompatibleEnv, match="algo.model=afterstate needs a plant"):
        DQNAgent(BatteryEnv(batch_size=1), DQNConfig(model="afterstate"), device="cpu")


@pytest.mark.parametrize(
    ("model", "settings", "named"),
    [
        ("afterstate", {"terminal_td": True}, "algo.model_kwargs.terminal_td is not a setting"),
        ("afterstate", {"hours": 12}, "algo.model_kwargs.hours is not a setting"),
        ("afterstate_plan", {"hours": -1}, "algo.model_kwargs.hours=-1 is invalid"),
        ("afterstate_plan", {"segments": -2}, "algo.model_kwargs.segments=-2 is invalid"),
        ("afterstate_plan", {"terminal_td": "often"}, "algo.model_kwargs.terminal_td of"),
        ("mlp", {"hours": 1}, "it has no settings"),
        (
            "resnet",
            {},
            "algo.model=resnet is not one of the q_network models: choose one of afterstate",
        ),
    ],
)
def test_a_model_or_setting_it_does_not_have_is_refused_with_the_config(model, settings, named):
    with pytest.raises(ConfigError, match=named):
        DQNConfig(model=model, model_kwargs=settings)


def test_n_steps_below_one_is_refused():
    with pytest.raises(ValueError, match="algo.n_steps=0 is invalid"):
        DQNAgent(BatteryEnv(batch_size=1), DQNConfig(n_steps=0), device="cpu")
