"""Tests of the tank's offset-free MPC: the estimator, the planner, the tuner and the policy."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

from rl4eng.plants import TankLevelEnv, TankVaryingEnv
from rl4eng.plants.tank.mpc import TankMPC, mpc_returns, tune_mpc, tuned_mpc
from rl4eng.plants.tank.optimal import TankOptimal
from rl4eng.plants.tank.tuning import training_draws

NOISE_FREE = {"measurement_noise_std_range": None, "inflow_disturbance_std_range": None}


#: one torch thread per module (tests/conftest.py): the cores are shared.
pytestmark = pytest.mark.usefixtures("one_thread")


def run(env, policy, steps: int | None = None, seed: int = 0):
    """The stacked transitions of one episode of every plant from the starts of ``seed``."""
    env.set_seed(seed)
    td, out = env.reset(), []
    for _ in range(steps or env.max_steps):
        td = env.step(policy(td))
        out.append(td.clone())
        td = step_mdp(td, keep_other=True)
    return torch.stack(out, dim=-1)


@pytest.mark.parametrize("outlet", [0.4, 0.6])
def test_the_disturbance_state_removes_the_offset_of_a_wrong_model(outlet):
    # The model says 0.5; the plant's outlet differs. The certainty-equivalent MPC settles off
    # the setpoint; the offset-free one estimates the extra inflow and settles on it.
    env = TankLevelEnv(batch_size=8, seed=3, outlet_coefficient=outlet)
    offset = {}
    for free in (True, False):
        traj = run(env, TankMPC(env, offset_free=free))
        offset[free] = (traj["next", "level"][:, -20:, 0] - 5.0).abs().mean().item()
        if free:
            # the estimate of the extra inflow: the model's outflow minus the plant's
            expected = (0.5 - outlet) * 5.0**0.5
            estimate = traj["mpc_state"][:, -1, 1]  # what the policy remembered last
            target = torch.full_like(estimate, expected)
            torch.testing.assert_close(estimate, target, atol=0.01, rtol=0)
    assert offset[True] < 0.005
    assert offset[False] > 0.05


def test_on_the_nominal_plant_it_is_as_good_as_the_optimum():
    env = TankLevelEnv(batch_size=16, seed=4)
    mpc = run(env, TankMPC(env))["next", "reward"].sum((-2, -1))
    best = run(env, TankOptimal(env))["next", "reward"].sum((-2, -1))
    assert (mpc.mean() - best.mean()).abs() < 2e-3 * best.mean().abs()


def test_the_kalman_filter_averages_the_measurement_noise():
    env = TankLevelEnv(batch_size=64, seed=5, measurement_noise_std=0.1)
    traj = run(env, TankMPC(env, r_measurement=0.01, q_level=1e-4))
    late = slice(40, None)
    estimate = traj["mpc_state"][:, late, 0]
    true = traj["level"][:, late, 0].double()
    measured = traj["observation"][:, late, 0].double()
    assert (estimate - true).std() < 0.6 * (measured - true).std()


def test_discrete_actions_are_flow_rate_indices_and_memory_restarts_with_the_episode():
    env = TankLevelEnv(batch_size=4, seed=6, action_mode="discrete")
    policy = TankMPC(env)
    td = policy(env.reset())
    assert td["action"].dtype == torch.int64 and td["action"].shape == (4,)
    assert env.action_spec.is_in(td["action"])
    nxt = step_mdp(env.step(td), keep_other=True)
    assert policy(nxt.clone())["mpc_state"].shape == (4, 2)
    # At step_count == 0 the remembered estimate is ignored: the same action as a fresh start.
    fresh = TensorDict(env._observe(), batch_size=[4])
    fresh["step_count"] = torch.zeros_like(fresh["step_count"])
    stale = fresh.clone().update({k: nxt[k] for k in policy.memory_keys})
    assert torch.equal(policy.act(fresh), policy.act(stale))


def test_the_tuners_simulation_is_the_envs_rollout():
    env = TankVaryingEnv(**NOISE_FREE)
    result = tune_mpc(env, seed=31, n_plants=8)
    assert tune_mpc(env, seed=31, n_plants=8) is result  # deterministic, cached
    draws = training_draws(env, 8, 31)
    settings = {k: getattr(result, k) for k in ("q_level", "q_disturbance", "r_measurement")}
    simulated = mpc_returns(env, draws, [settings])[0]
    policy = TankMPC(env, **settings)
    rolled = env.with_batch(8, seed=31).rollout(100, policy)
    torch.testing.assert_close(rolled["level"][:, 0, 0], draws.starts)
    returns = rolled["next", "reward"].sum((-2, -1)).double()
    torch.testing.assert_close(simulated, returns, atol=2e-3, rtol=0)


def test_tuned_on_the_training_plants_it_keeps_their_settings_on_another():
    train = TankVaryingEnv(**NOISE_FREE)
    plant = TankLevelEnv(outlet_coefficient=0.4)
    frozen = tuned_mpc(plant, tune_seed=31, tuned_on=train)
    assert frozen.tuning == tune_mpc(train, seed=31)
    assert frozen.q_disturbance == frozen.tuning.q_disturbance
    nominal = tuned_mpc(plant, tune_seed=31, tuned_on=train, offset_free=False)
    assert nominal.q_disturbance == 0.0 and not nominal.offset_free


def test_a_horizon_below_one_step_is_rejected():
    with pytest.raises(ValueError, match="horizon"):
        TankMPC(TankLevelEnv(), horizon=0)


@pytest.mark.slow
def test_the_observers_covariances_are_the_ones_the_tuner_picks_on_the_training_draws():
    # env.observer runs the MPC's filter with fixed covariances: they must stay what tune_mpc
    # selects on env=tank_varying's training draws (tune seed 12345), or the docstring lies.
    from rl4eng.plants.tank.estimator import OBSERVER_COVARIANCES

    tuning = tune_mpc(TankVaryingEnv(batch_size=1), seed=12345)
    picked = {k: getattr(tuning, k) for k in OBSERVER_COVARIANCES}
    assert picked == pytest.approx(OBSERVER_COVARIANCES)
