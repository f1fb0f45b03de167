"""Tests of the plants' baselines: the chapter's numbers through the envs, PID memory, tuning, batching."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

from rl4eng.chapter import ChapterPIDController
from rl4eng.plants import PLANTS, BatteryEnv, GridWorldEnv, TankLevelEnv, make_env, plant_of
from rl4eng.plants.battery.baselines import CHAPTER_THRESHOLDS, HoldPolicy, RulePolicy, rule_action
from rl4eng.plants.battery.tuning import rule_returns, tune_rule, tuned_rule
from rl4eng.plants.env import training_starts
from rl4eng.plants.tank.baselines import PIDPolicy, chapter_pid, nearest_index, pid_output
from rl4eng.plants.tank.tuning import pid_returns, tune_pid, tuned_pid
from rl4eng.random_policy import RandomPolicy


def make_baselines(env):
    """The baselines the plant of ``env`` declares, tuned with the default tune seed."""
    return plant_of(env).baselines(env, tune_seed=12345)


EVAL_SEED = 1000


# ------------------------------------------------------------------ the chapter's code (rl4eng.chapter)
def chapter_run_pid_control(initial_level, setpoint, n_steps, dt, flow_rates=None):
    """The chapter's ``run_pid_control``; with ``flow_rates``, the output goes to the nearest rate."""
    A = 1.0
    k = 0.5
    pid = ChapterPIDController(Kp=0.8, Ki=0.1, Kd=0.2, setpoint=setpoint, dt=dt)
    level = initial_level
    levels = [level]
    actions = []
    for _ in range(n_steps):
        F_in = pid.compute(level)
        if flow_rates is not None:
            F_in = flow_rates[int(np.argmin(np.abs(np.asarray(flow_rates) - F_in)))]
        actions.append(F_in)
        F_out = k * np.sqrt(max(level, 0))
        dh_dt = (F_in - F_out) / A
        level = max(0, level + dh_dt * dt)
        levels.append(level)
    return np.array(levels), np.array(actions)


def chapter_rule_cost(initial_battery):
    """The chapter's ``simple_rule_strategy`` on its ``BatteryEnv`` from a given initial charge."""
    capacity, charge_rate, efficiency, base_load = 10.0, 2.0, 0.9, 1.0
    hours = np.arange(24)
    prices = 0.05 + 0.10 * np.exp(-((hours - 16) ** 2) / 20) + 0.03 * np.sin(hours * np.pi / 12)
    battery = initial_battery
    total_cost = 0
    for hour in range(24):
        price = prices[hour]
        if price < 0.06:
            action = 0  # Charge
        elif price > 0.10:
            action = 2  # Discharge
        else:
            action = 1  # Hold
        if action == 0:
            energy_bought = charge_rate
            battery = min(capacity, battery + energy_bought * efficiency)
            grid_energy = base_load + energy_bought
        elif action == 1:
            grid_energy = base_load
        else:
            energy_available = min(battery, charge_rate)
            battery -= energy_available
            grid_energy = max(0, base_load - energy_available * efficiency)
        total_cost += price * grid_energy
    return total_cost


# ------------------------------------------------------------------ helpers
def forced_reset(env: TankLevelEnv, levels) -> TensorDict:
    """Reset ``env`` and put every plant at ``levels`` (m); return the matching tensordict."""
    td = env.reset()
    levels = torch.as_tensor(levels, dtype=torch.float32).reshape(env.batch_size)
    env.level = levels.clone()
    env.measured_level = levels.clone()
    td.update(env._observe())
    return td


def episode(policy, level: float, n_steps: int = 100, **env_kwargs) -> TensorDict:
    """One batch-1 tank episode of ``policy`` from ``level``, run with ``env.rollout``."""
    env = TankLevelEnv(**env_kwargs)
    td = forced_reset(env, [level])
    return env.rollout(n_steps, policy, auto_reset=False, tensordict=td)[0]


def manual_loop(env, policy, td, n_steps: int) -> tuple[list[TensorDict], TensorDict]:
    """``td = policy(td); td = env.step(td); td = step_mdp(td, keep_other=True)``, n times."""
    steps = []
    for _ in range(n_steps):
        td = env.step(policy(td))
        steps.append(td.clone())
        td = step_mdp(td, keep_other=True)
    return steps, td


def mean_return(env, policy, n_steps: int) -> float:
    """Mean first-episode return of ``policy`` on a fresh reset of ``env``."""
    trajectory = env.rollout(n_steps, policy)
    return float(trajectory["next", "reward"].sum((-2, -1)).mean())


# ------------------------------------------------------------------ tank: the chapter's PID
def test_chapter_pid_mse_from_level_2_through_env():
    trajectory = episode(chapter_pid(TankLevelEnv()), 2.0)
    levels = torch.cat([trajectory["level"][:1, 0], trajectory["next", "level"][:, 0]])
    assert levels.shape == (101,)
    mse = float(((levels - 5.0) ** 2).mean())
    assert round(mse, 4) == 0.2677
    ref_levels, ref_actions = chapter_run_pid_control(2.0, 5.0, 100, 0.5)
    np.testing.assert_allclose(levels.numpy(), ref_levels, atol=1e-4)
    np.testing.assert_allclose(trajectory["action"][:, 0].numpy(), ref_actions, atol=1e-4)
    # the chapter's derivative kick: the first output is P + I + D = 2.4 + 0.15 + 1.2, clipped
    assert float(trajectory["action"][0, 0]) == pytest.approx(2.0)


def test_chapter_pid_discrete_matches_nearest_rate_oracle():
    env_kwargs = {"action_mode": "discrete"}
    trajectory = episode(chapter_pid(TankLevelEnv(**env_kwargs)), 2.0, **env_kwargs)
    assert trajectory["action"].dtype == torch.int64
    assert trajectory["action"].shape == (100,)
    levels = torch.cat([trajectory["level"][:1, 0], trajectory["next", "level"][:, 0]])
    rates = [0.0, 0.5, 1.0, 1.5, 2.0]
    ref_levels, ref_actions = chapter_run_pid_control(2.0, 5.0, 100, 0.5, flow_rates=rates)
    np.testing.assert_allclose(levels.numpy(), ref_levels, atol=1e-4)
    np.testing.assert_allclose(np.asarray(rates)[trajectory["action"].numpy()], ref_actions)


def test_nearest_index():
    rates = torch.tensor([0.0, 0.5, 1.0, 1.5, 2.0])
    value = torch.tensor([0.0, 0.2, 0.25, 0.3, 1.1, 1.9, 2.0])
    assert nearest_index(value, rates).tolist() == [0, 0, 0, 1, 2, 4, 4]


def test_discrete_action_is_nearest_rate_of_continuous_output():
    cont_env = TankLevelEnv(batch_size=64, seed=3)
    disc_env = TankLevelEnv(batch_size=64, seed=3, action_mode="discrete")
    td = cont_env.reset()
    for gains in ({"kp": 0.8, "ki": 0.1, "kd": 0.2}, {"kp": 0.3, "ki": 0.05, "kd": 0.0}):
        output = PIDPolicy(cont_env, **gains).act(td.clone())
        index = PIDPolicy(disc_env, **gains).act(td.clone())
        expected = (output - disc_env.flow_rates).abs().argmin(-1)
        assert torch.equal(index, expected)


def test_memory_carried_by_rollout_and_manual_loop():
    policy = chapter_pid(TankLevelEnv())
    rolled = episode(policy, 2.0)
    env = TankLevelEnv()
    steps, last = manual_loop(env, policy, forced_reset(env, [2.0]), 100)
    manual = torch.stack(steps)[:, 0]
    assert torch.equal(manual["action"], rolled["action"])
    assert "pid_integral" in last and "pid_prev_error" in last
    # the memory travelled: the integral after k steps is the sum of e * dt so far
    errors = 5.0 - rolled["observation"][:, 0]
    np.testing.assert_allclose(
        rolled["pid_integral"][:, 0].numpy(), torch.cumsum(errors * 0.5, 0).numpy(), rtol=1e-5
    )
    assert torch.allclose(rolled["pid_prev_error"][:, 0], errors)


@pytest.mark.slow
@pytest.mark.parametrize("tuned", [False, True])
def test_pid_memory_is_per_plant(tuned):
    env = TankLevelEnv(batch_size=2)
    policy = tuned_pid(env) if tuned else chapter_pid(env)
    together = env.rollout(100, policy, auto_reset=False, tensordict=forced_reset(env, [2.0, 8.0]))
    for i, level in enumerate((2.0, 8.0)):
        alone = episode(policy, level)
        assert torch.allclose(together[i]["action"], alone["action"], atol=1e-6)
        assert torch.allclose(together[i]["next", "level"], alone["next", "level"], atol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("tuned", [False, True])
def test_partial_reset_clears_only_that_plant(tuned):
    env = TankLevelEnv(batch_size=2, seed=7)
    policy = tuned_pid(env) if tuned else chapter_pid(env)
    _, td = manual_loop(env, policy, forced_reset(env, [2.0, 8.0]), 30)
    td.set("_reset", torch.tensor([[True], [False]]))
    td = env.reset(td)
    assert td["step_count"][:, 0].tolist() == [0, 30]
    new_level = float(td["level"][0, 0])
    # then a rollout that resets plant 1 alone when it is truncated, 70 steps later
    rolled = env.rollout(100, policy, auto_reset=False, tensordict=td, break_when_any_done=False)
    uninterrupted = episode(policy, 8.0)
    fresh_0 = episode(policy, new_level)
    assert torch.allclose(rolled[0]["action"], fresh_0["action"], atol=1e-6)
    assert torch.allclose(rolled[1, :70]["action"], uninterrupted[30:]["action"], atol=1e-6)
    assert int(rolled[1, 70]["step_count"]) == 0
    fresh_1 = episode(policy, float(rolled[1, 70]["level"][0]), n_steps=30)
    assert torch.allclose(rolled[1, 70:]["action"], fresh_1["action"], atol=1e-6)


def test_anti_windup_and_derivative_on_measurement():
    kw = {"kp": 1.0, "ki": 1.0, "kd": 0.0, "dt": 0.5, "low": 0.0, "high": 2.0}
    e = torch.tensor([3.0, -3.0, 0.5])
    i = torch.tensor([1.0, 1.0, 1.0])
    d = torch.zeros(3)
    out, new_i = pid_output(e, i, d, anti_windup=True, **kw)
    # saturated high with e > 0: frozen; saturated low with e < 0: frozen; inside: integrates
    assert new_i.tolist() == [1.0, 1.0, 1.25]
    assert out.tolist() == [2.0, 0.0, 1.75]
    _, wound = pid_output(e, i, d, anti_windup=False, **kw)
    assert wound.tolist() == [2.5, -0.5, 1.25]
    # no derivative kick at the start: the first output is Kp e + Ki e dt only
    env = TankLevelEnv(batch_size=1)
    td = forced_reset(env, [4.5])
    policy = PIDPolicy(
        env, kp=0.5, ki=0.2, kd=3.0, anti_windup=True, derivative_on_measurement=True
    )
    assert float(policy.act(td)) == pytest.approx(0.5 * 0.5 + 0.2 * 0.5 * 0.5)
    assert float(chapter_pid(env).act(td)) == pytest.approx(0.4 + 0.025 + 0.2 * 0.5 / 0.5)


def test_per_plant_gain_tensors():
    env = TankLevelEnv(batch_size=3)
    td = forced_reset(env, [2.0, 2.0, 2.0])
    kp = torch.tensor([0.1, 0.2, 0.3])
    policy = PIDPolicy(env, kp=kp, ki=0.0, kd=0.0)
    assert torch.allclose(policy.act(td)[:, 0], kp * 3.0)


# ------------------------------------------------------------------ tank: the tuned PID
@pytest.mark.slow
@pytest.mark.parametrize("mode", ["continuous", "discrete"])
def test_tuned_pid_beats_chapter_pid_on_held_out_starts(mode):
    env = TankLevelEnv(action_mode=mode)
    policy = tuned_pid(env, tune_seed=12345)
    result = policy.tuning
    # (Tuning time is measured by `python -m rl4eng.bench speed`, not asserted here.)
    assert (policy.kp, policy.ki, policy.kd) == (result.kp, result.ki, result.kd)
    assert policy.anti_windup and policy.derivative_on_measurement
    # deterministic given the seed
    again = tune_pid(env, seed=12345)
    assert (again.kp, again.ki, again.kd) == (result.kp, result.ki, result.kd)
    held_out = env.with_batch(256, seed=EVAL_SEED)
    tuned_return = mean_return(held_out, policy, 100)
    chapter_return = mean_return(env.with_batch(256, seed=EVAL_SEED), chapter_pid(env), 100)
    # a clear margin: the tuned PID has less than half the chapter's squared-error cost
    assert tuned_return > 0.5 * chapter_return
    assert tuned_return > chapter_return + 5.0


@pytest.mark.slow
def test_tuner_simulation_equals_env_rollout():
    env = TankLevelEnv()
    policy = tuned_pid(env, tune_seed=12345)
    starts = training_starts(env, 32, 12345, key="level")
    batch = env.with_batch(32, seed=12345)
    rolled = batch.rollout(100, policy)
    assert torch.allclose(rolled["level"][:, 0, 0], starts)
    env_returns = rolled["next", "reward"].sum((-2, -1)).double()
    gains = [torch.tensor([g]) for g in (policy.kp, policy.ki, policy.kd)]
    simulated = pid_returns(env, starts, *gains)[0]
    assert torch.allclose(simulated, env_returns, atol=1e-3)
    assert float(simulated.mean()) == pytest.approx(policy.tuning.train_return, abs=1e-9)


# ------------------------------------------------------------------ battery
def test_hold_daily_cost_is_sum_of_prices():
    env = BatteryEnv(batch_size=16, seed=EVAL_SEED)
    costs = -env.rollout(24, HoldPolicy())["next", "reward"].sum((-2, -1))
    assert torch.allclose(costs, torch.full_like(costs, sum(env.prices_list)), atol=1e-5)
    assert round(float(costs[0]), 2) == 1.99


def test_rule_action():
    price = torch.tensor([0.05, 0.06, 0.08, 0.10, 0.12])
    assert rule_action(price, 0.06, 0.10).tolist() == [0, 1, 1, 1, 2]
    # the charge test comes first, as in the chapter
    assert rule_action(price, 0.09, 0.07).tolist() == [0, 0, 0, 2, 2]


def test_rule_matches_chapter_code_and_chapter_mean_cost():
    env = BatteryEnv(batch_size=1000, seed=EVAL_SEED)
    trajectory = env.rollout(24, RulePolicy(*CHAPTER_THRESHOLDS))
    costs = -trajectory["next", "reward"].sum((-2, -1)).double()
    for i in range(5):
        expected = chapter_rule_cost(float(trajectory["charge"][i, 0, 0]))
        assert float(costs[i]) == pytest.approx(expected, abs=1e-5)
    # the chapter printed $2.00 +- 0.08 over 100 days; we measure 2.012 +- 0.085 over 1000
    assert abs(float(costs.mean()) - 2.00) < 0.03
    assert abs(float(costs.std()) - 0.08) < 0.02


def test_rule_tuned_at_least_as_good_as_chapter_rule():
    env = BatteryEnv()
    policy = tuned_rule(env, tune_seed=12345)
    result = policy.tuning
    assert (policy.low, policy.high) == (result.low, result.high)
    assert result.train_return >= result.chapter_train_return
    assert result.n_pairs == 25 * 26 // 2  # 24 distinct prices -> 25 thresholds
    held_out = mean_return(env.with_batch(512, seed=EVAL_SEED), policy, 24)
    chapter = mean_return(env.with_batch(512, seed=EVAL_SEED), RulePolicy(0.06, 0.10), 24)
    assert held_out >= chapter - 1e-6
    # the tuner's simulation is the env's: same returns on the training days
    starts = training_starts(env, 64, 12345, key="charge")
    rolled = env.with_batch(64, seed=12345).rollout(24, policy)
    env_returns = rolled["next", "reward"].sum((-2, -1)).double()
    simulated = rule_returns(env, starts, torch.tensor([policy.low]), torch.tensor([policy.high]))
    assert torch.allclose(simulated[0], env_returns, atol=1e-5)
    again = tune_rule(env, seed=12345)
    assert (again.low, again.high) == (result.low, result.high)


# ------------------------------------------------------------------ random
@pytest.mark.parametrize("name", ["tank", "battery", "gridworld"])
def test_random_policy_is_reproducible_and_in_spec(name):
    env = make_env(name, batch_size=64)
    torch.manual_seed(0)
    first = env.with_batch(64, seed=EVAL_SEED).rollout(20, RandomPolicy(env, seed=5))
    torch.manual_seed(1)  # the global generator is not used
    second = env.with_batch(64, seed=EVAL_SEED).rollout(20, RandomPolicy(env, seed=5))
    assert torch.equal(first["action"], second["action"])
    policy = RandomPolicy(env, seed=5)
    td = env.reset()
    a = policy.act(td)
    policy.reset_seed()
    assert torch.equal(policy.act(td), a)
    assert not torch.equal(RandomPolicy(env, seed=6).act(td), a)
    assert env.action_spec.is_in(a)
    if name == "tank":
        assert a.dtype == torch.float32 and a.shape == (64, 1)
        assert float(a.min()) >= 0.0 and float(a.max()) <= env.max_inflow
    else:
        assert a.dtype == torch.int64 and a.shape == (64,)
        assert set(a.tolist()) == set(range(env.n_actions))


# ------------------------------------------------------------------ registry and batching
#: what each plant's table shows before the agent (the optimum last).
BASELINES = {
    "tank": ["pid", "pid_tuned", "random", "optimal"],
    "tank_varying": ["pid", "pid_tuned", "mpc", "mpc_nominal", "random", "optimal"],
    "battery": ["hold", "rule", "rule_tuned", "random", "optimal"],
    "battery_market": ["hold", "rule", "rule_tuned", "mpc", "mpc_forecast", "random", "optimal"],
    "gridworld": ["random", "optimal"],
}


@pytest.mark.parametrize("name", sorted(BASELINES))
def test_each_plant_names_its_baselines_without_building_them(name, monkeypatch):
    from rl4eng.plants import get_plant, make_env

    plant, env = get_plant(name), make_env(name)
    factories = plant.baseline_factories(env, tune_seed=0)
    # Names come from the one declaration; building (tuning) any of them here would fail.
    monkeypatch.setattr(
        type(plant), "baseline_factories", lambda *a, **k: {n: None for n in factories}
    )
    assert [*plant.baseline_names(env), "optimal"] == BASELINES[name]
    frozen = plant.baseline_names(env, frozen=True)
    assert frozen[len(factories) :] == tuple(f"{n}_frozen" for n in plant.tuned_baselines)


@pytest.mark.slow
def test_make_baselines_names():
    assert {"tank", "battery", "gridworld"} <= set(PLANTS)
    assert list(make_baselines(TankLevelEnv())) == ["pid", "pid_tuned", "random"]
    assert list(make_baselines(BatteryEnv())) == ["hold", "rule", "rule_tuned", "random"]
    assert list(make_baselines(GridWorldEnv())) == ["random"]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "params"),
    [
        ("tank", {}),
        ("tank", {"action_mode": "discrete"}),
        ("battery", {}),
        ("gridworld", {}),
    ],
)
def test_every_baseline_at_batch_sizes_1_and_64(name, params):
    built_on = make_env(name, **params)  # batch 1: the policies must not depend on it
    for batch_size in (1, 64):
        env = make_env(name, batch_size=batch_size, **params)
        for label, policy in make_baselines(built_on).items():
            trajectory = env.rollout(env.max_steps, policy, break_when_any_done=False)
            assert trajectory.shape[0] == batch_size, label
            action = trajectory["action"]
            expected = (batch_size, env.max_steps, *env.action_spec.shape[1:])
            assert action.shape == expected, label
            assert action.dtype == env.action_spec.dtype, label
            assert env.action_spec.is_in(action[:, 0]), label
            assert torch.isfinite(trajectory["next", "reward"]).all(), label


@pytest.mark.slow
def test_tank_baselines_at_a_batch_shape():
    env = TankLevelEnv(batch_size=(2, 3))
    for policy in make_baselines(TankLevelEnv()).values():
        trajectory = env.rollout(10, policy)
        assert trajectory["action"].shape == (2, 3, 10, 1)
    assert math.isfinite(float(trajectory["next", "reward"].sum()))
