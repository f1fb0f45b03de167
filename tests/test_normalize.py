"""The default agents' calibration: observation and reward scales taken from the plant itself."""

from __future__ import annotations

import pytest
import torch
from torchrl.data import Bounded, Composite

from rl4eng.agents import make_agent
from rl4eng.agents.normalize import calibrate, episodes_end_terminal
from rl4eng.agents.ppo import MINIBATCH, PPOConfig
from rl4eng.plants import BatteryEnv, TankLevelEnv, TankVaryingEnv


def test_calibration_is_reproducible_and_leaves_the_global_random_state_alone():
    env = TankVaryingEnv(batch_size=4, seed=3, observer=True)
    rng = torch.get_rng_state()
    first = calibrate(env, gamma=0.99)
    assert torch.equal(torch.get_rng_state(), rng)  # the global random state untouched
    again = calibrate(TankVaryingEnv(batch_size=9, seed=8, observer=True), gamma=0.99)
    # The plant's config decides, not the training env's batch size or seed.
    assert torch.equal(first.loc, again.loc) and torch.equal(first.scale, again.scale)
    assert first.reward_scale == again.reward_scale
    assert first.loc.shape == (env.n_observations,) and (first.scale > 0).all()
    assert first.source == "random actions"
    assert first.reward_source == "random actions"  # a plant without a calibration policy


def test_a_constant_feature_is_centred_at_unit_scale():
    # The chapter tank's setpoint (third feature) is 5 m in every episode.
    calibration = calibrate(TankLevelEnv(batch_size=2), gamma=0.99)
    assert calibration.loc[2] == pytest.approx(5.0)
    assert calibration.scale[2] == 1.0
    assert (calibration.scale[:2] != 1.0).all()


def test_the_reward_scale_is_one_over_the_rms_return_to_go_under_random_actions():
    env = BatteryEnv(batch_size=2)
    calibration = calibrate(env, gamma=1.0, plants=64, seed=5)
    # Recompute it by hand from the same random episode.
    from rl4eng.random_policy import RandomPolicy

    copy = env.with_batch(64, seed=5)
    rollout = copy.rollout(copy.max_steps, RandomPolicy(copy, seed=5), break_when_any_done=False)
    rewards = rollout["next", "reward"][..., 0].double()
    to_go = rewards.flip(-1).cumsum(-1).flip(-1)
    assert calibration.reward_scale == pytest.approx(1.0 / float(to_go.pow(2).mean().sqrt()))


def test_declared_finite_bounds_are_mapped_onto_minus_one_to_one():
    env = TankLevelEnv(batch_size=2)
    env.observation_spec = Composite(
        {
            **{k: v for k, v in env.observation_spec.items() if k != "observation"},
            "observation": Bounded(
                low=torch.tensor([0.0, -10.0, 0.0]).expand(2, 3),
                high=torch.tensor([10.0, 10.0, 10.0]).expand(2, 3),
                shape=(2, 3),
            ),
        },
        shape=(2,),
    )
    calibration = calibrate(env, gamma=0.99)
    assert calibration.source == "bounds"
    torch.testing.assert_close(calibration.loc, torch.tensor([5.0, 0.0, 5.0]))
    torch.testing.assert_close(calibration.scale, torch.tensor([5.0, 10.0, 5.0]))


def test_ppos_networks_read_the_standardised_observation_and_checkpoint_it():
    env = TankVaryingEnv(batch_size=4, seed=3, observer=True)
    calibration = calibrate(env, gamma=0.99)
    agent = make_agent("ppo", env, PPOConfig())
    state = agent.state_dict()
    torch.testing.assert_close(state["critic.module.0.norm.loc"], calibration.loc)  # saved
    td = env.reset()
    with torch.no_grad():
        value = agent.critic(td.clone())["state_value"]
        scaled = (td["observation"] - calibration.loc) / calibration.scale
        expected = agent.critic.module[1](scaled)
    torch.testing.assert_close(value, expected)
    assert agent.advantage.tensor_keys.reward == "scaled_reward"


def test_a_fixed_obs_scale_replaces_the_calibrated_norm():
    env = TankLevelEnv(batch_size=2)
    agent = make_agent("ppo", env, PPOConfig(obs_scale=[0.2, 0.4, 0.2], reward_scale=1.0))
    assert "critic.module.0.scale" in agent.state_dict()
    assert not any(".norm." in key for key in agent.state_dict())
    assert agent.advantage.tensor_keys.reward == "reward"


def test_the_batch_shape_is_derived_from_the_episode_where_left_to_the_plant():
    tank = PPOConfig().resolved(TankLevelEnv(batch_size=1))  # 100 steps per episode
    assert (tank.steps_per_batch, tank.num_envs) == (100, 128)
    assert tank.minibatch_size == MINIBATCH  # 512 of the 12,800 frames
    assert tank.eval_interval == 409_600 // 8
    battery = PPOConfig().resolved(BatteryEnv(batch_size=1))  # 24 steps
    assert (battery.steps_per_batch, battery.num_envs) == (24, 512)
    small = PPOConfig(num_envs=4, steps_per_batch=10).resolved(TankLevelEnv(batch_size=1))
    assert small.minibatch_size == 40  # a batch below MINIBATCH is one minibatch
    given = PPOConfig(
        num_envs=16,
        steps_per_batch=3,
        minibatch_size=4,
        eval_interval=7,
        gamma=0.99,
        action_distribution="normal",
        horizon_terminal=False,
        keep_best=False,
    )
    assert given.resolved(BatteryEnv(batch_size=1)) == given


def test_the_discount_is_one_where_every_episode_ends_terminal_within_its_horizon():
    # The battery's day ends terminal (its daily cost is the objective); the tank's episode is
    # cut at max_steps (truncated: the tank would go on).
    assert episodes_end_terminal(BatteryEnv(batch_size=1))
    assert not episodes_end_terminal(TankLevelEnv(batch_size=1))
    assert not episodes_end_terminal(BatteryEnv(batch_size=1), within=23)
    assert PPOConfig().resolved(BatteryEnv(batch_size=1)).gamma == 1.0
    assert PPOConfig().resolved(TankLevelEnv(batch_size=1)).gamma == 0.99
    # Terminal, but longer than 0.99's horizon of 100 steps: discounted.
    assert PPOConfig().resolved(BatteryEnv(batch_size=1, hours=100)).gamma == 1.0
    assert PPOConfig().resolved(BatteryEnv(batch_size=1, hours=101)).gamma == 0.99
    rng = torch.get_rng_state()
    episodes_end_terminal(BatteryEnv(batch_size=1))
    assert torch.equal(torch.get_rng_state(), rng)  # its own random actions
    assert PPOConfig(gamma=0.9).resolved(BatteryEnv(batch_size=1)).gamma == 0.9
