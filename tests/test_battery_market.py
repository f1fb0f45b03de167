"""The market battery: splits, what the policy may see, the exact optimum, the baselines."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from helpers import drive
from tensordict import TensorDict
from torchrl.collectors import Collector

from rl4eng.agents.dqn import DQNAgent, DQNConfig
from rl4eng.evaluate import evaluate, reference_policies
from rl4eng.plants import get_plant
from rl4eng.plants.battery.env import battery_dynamics
from rl4eng.plants.battery_market import (
    BatteryMarketEnv,
    ChargeLattice,
    MarketOptimal,
    backward_induction,
)
from rl4eng.plants.battery_market.afterstate import _Rows
from rl4eng.plants.battery_market.baselines import MPCPolicy, naive_forecast, published_forecast
from rl4eng.plants.battery_market.models import afterstate_q_network
from rl4eng.plants.battery_market.tuning import fit_ridge_forecaster

#: one torch thread per module (tests/conftest.py): the cores are shared.
pytestmark = pytest.mark.usefixtures("one_thread")


def random_actions(env, steps, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 3, (steps, *env.batch_size), generator=g)


# ------------------------------------------------------------------ physics
def test_battery_dynamics_without_export_is_the_chapters_formula():
    charge = torch.linspace(0.0, 10.0, 101).repeat_interleave(3)
    action = torch.arange(3).repeat(101)
    after, grid = battery_dynamics(
        charge, action, capacity=10.0, charge_rate=2.0, efficiency=0.9, base_load=1.0
    )
    released = torch.minimum(charge, torch.full_like(charge, 2.0))
    chapter = torch.where(
        action == 0,
        torch.full_like(charge, 3.0),
        torch.where(action == 2, (1.0 - released * 0.9).clamp(min=0.0), torch.ones_like(charge)),
    )
    assert torch.equal(grid, chapter)
    _, exported = battery_dynamics(
        charge, action, capacity=10.0, charge_rate=2.0, efficiency=0.9, base_load=1.0, export=True
    )
    full = (action == 2) & (charge >= 2.0)
    torch.testing.assert_close(exported[full], torch.full_like(exported[full], 1.0 - 1.8))
    assert torch.equal(exported[~full & (action != 2)], grid[~full & (action != 2)])


# ------------------------------------------------------------------ splits and episodes
def test_splits_are_disjoint_and_every_shown_price_lies_in_the_split():
    for split, (first, last) in (
        ("train", ("2020-01-01", "2022-12-31")),
        ("validation", ("2023-01-01", "2023-12-31")),
        ("test", ("2024-01-01", "2024-12-31")),
    ):
        env = BatteryMarketEnv(split=split)
        starts = env.starts.numpy()
        dates = env.series.local_dates
        assert (dates[starts] >= np.datetime64(first)).all()
        assert (dates[starts + env.hours + 24] <= np.datetime64(last)).all()
        assert (env.series.local_hour[starts] == 0).all()  # local midnight
    with pytest.raises(ValueError, match="overlap"):
        BatteryMarketEnv(validation_dates=["2022-12-01", "2023-12-31"])


def test_each_plant_of_a_batch_has_its_own_week_and_the_batch_one_plant_agrees():
    env = BatteryMarketEnv(batch_size=64, seed=3, split="validation")
    td = env.reset()
    assert env.start.unique().numel() > 40  # 64 draws among 357 days
    actions = random_actions(env, env.max_steps, seed=1)
    big = drive(env, actions, td)
    for i in (0, 17, 63):
        one = BatteryMarketEnv(batch_size=1, split="validation")
        td1 = one.reset()
        one.start, one.charge = env_start(big, i), big["charge"][0, i].reshape(1).clone()
        td1.update(one._observe())
        small = drive(one, actions[:, i : i + 1], td1)
        for key in big.keys(True, True):
            assert torch.equal(big[key][:, i], small[key][:, 0]), key


def env_start(trajectory, i):
    return trajectory["episode_start"][0, i].reshape(1).clone()


def test_plant_state_round_trip_continues_exactly():
    env = BatteryMarketEnv(batch_size=8, seed=5)
    actions = random_actions(env, 30, seed=2)
    drive(env, actions[:10])
    state = env.get_plant_state()
    assert set(state) == {"charge", "start", "step_count", "rng"}
    first = drive(env, actions[10:], _td(env))
    other = BatteryMarketEnv(batch_size=8, seed=99)
    other.reset()
    other.set_plant_state(state)
    second = drive(other, actions[10:], _td(other))
    for key in first.keys(True, True):
        assert torch.equal(first[key], second[key]), key


def _td(env):
    from tensordict import TensorDict

    out = env._observe()
    false = torch.zeros((*env.batch_size, 1), dtype=torch.bool)
    out.update(done=false, terminated=false.clone(), truncated=false.clone())
    return TensorDict(out, batch_size=env.batch_size)


# ------------------------------------------------------------------ what the policy may see
OBSERVED = ("observation", "state", "price", "price_history", "price_ahead", "hour_of_day")


@pytest.mark.parametrize(
    ("price_info", "horizon", "options"),
    [
        ("past", 0, {}),
        ("day_ahead", 24, {}),
        # the forecast and the window statistics are functions of what may be seen too
        ("past", 0, {"forecast_features": True, "window_features": True}),
        ("day_ahead", 24, {"window_features": True}),
    ],
)
def test_observation_never_depends_on_prices_beyond_the_allowed_horizon(
    price_info, horizon, options
):
    steps = 30
    a = BatteryMarketEnv(batch_size=16, seed=4, price_info=price_info, **options)
    b = BatteryMarketEnv(batch_size=16, seed=4, price_info=price_info, **options)
    actions = random_actions(a, steps, seed=3)
    td_a = a.reset()
    b.reset()
    # b's market: every price after hour t + horizon of each plant's week replaced by noise.
    t = steps
    cut = int(a.start.min()) + t + horizon + 1
    changed = b.series_prices.clone()
    changed[cut:] = torch.rand(changed.numel() - cut) - 0.2
    b.series_prices = changed
    traj_a, traj_b = drive(a, actions, td_a), drive(b, actions, _td(b))
    # every plant whose hour t + horizon is before the cut sees the same at hours 0..t
    same = (a.start + t + horizon) < cut
    assert same.any()
    for key in OBSERVED:
        if key not in traj_a:
            continue
        assert torch.equal(traj_a["next", key][:, same], traj_b["next", key][:, same]), key
    # ...and a change inside the horizon does change it (so this test can fail)
    c = BatteryMarketEnv(batch_size=16, seed=4, price_info=price_info, **options)
    c.reset()
    inside = c.series_prices.clone()
    index = c.start + t + horizon
    inside[index] += 0.5
    c.series_prices = inside
    traj_c = drive(c, actions, _td(c))
    assert not torch.equal(traj_a["next", "observation"][-1], traj_c["next", "observation"][-1])


def test_observation_layout_and_scaling():
    env = BatteryMarketEnv(batch_size=4, price_info="day_ahead", calendar="onehot")
    td = env.reset()
    obs = td["observation"]
    assert obs.shape[-1] == env.n_observations == 1 + 48 + 24 + 2 + 43 + 2
    assert obs[..., : 1 + 48 + 24].abs().max() <= 10.0
    torch.testing.assert_close(obs[..., -2], td["charge"][..., 0] / env.capacity)
    assert torch.equal(obs[..., -1], torch.ones(4))  # the whole episode ahead
    onehot = obs[..., 75:118]
    assert torch.equal(onehot.sum(-1), torch.full((4,), 3.0))
    assert int(td["state"].max()) < env.n_states
    low, high = get_plant("battery_market").observation_bounds(env)
    assert low.shape == high.shape == (env.n_observations,)


@pytest.mark.parametrize(
    ("price_info", "options", "extra"),
    [
        ("past", {"window_features": True}, 4),
        ("past", {"forecast_features": True}, 23),
        ("past", {"forecast_features": True, "window_features": True}, 23 + 8),
        ("day_ahead", {"window_features": True}, 8),
    ],
)
def test_optional_features_follow_the_base_observation_within_their_bounds(
    price_info, options, extra
):
    plain = BatteryMarketEnv(batch_size=64, seed=2, price_info=price_info)
    env = BatteryMarketEnv(batch_size=64, seed=2, price_info=price_info, **options)
    actions = random_actions(env, 40, seed=1)
    obs = drive(env, actions)["next", "observation"]
    base = drive(plain, actions)["next", "observation"]
    assert env.n_observations == plain.n_observations + extra == obs.shape[-1]
    # the base layout is unchanged, the optional features come after it
    assert torch.equal(obs[..., : plain.n_observations], base)
    low, high = get_plant("battery_market").observation_bounds(env)
    assert low.shape == high.shape == (env.n_observations,)
    flat = obs.reshape(-1, obs.shape[-1]).numpy()
    assert (flat >= low).all() and (flat <= high).all()
    if options.get("window_features"):
        rank = obs[..., plain.n_observations + (23 if "forecast_features" in options else 0)]
        # the rank of the price now among the last 23 hours, as a fraction
        relative = obs[..., : 1 + plain.price_history]
        expected = (relative[..., 1:24] < relative[..., :1]).float().mean(-1)
        torch.testing.assert_close(rank, expected)


def test_forecast_features_are_the_mpc_forecasters_forecast():
    env = BatteryMarketEnv(batch_size=8, seed=3, split="validation", forecast_features=True)
    td = env.reset()
    forecaster = fit_ridge_forecaster(env)
    assert forecaster is env.forecaster  # one fit, on the train split, shared
    hours = forecaster(td, 24)[..., 1:24]  # $/kWh, hours t+1 .. t+23
    recent = torch.cat([td["price"], td["price_history"]], -1)[..., : env.price_history]
    level = recent.mean(-1, keepdim=True)
    spread = recent.std(-1, keepdim=True).clamp(min=1e-3)
    shown = td["observation"][..., env.n_base_features + 2 :]
    expected = ((hours - level) / spread).clamp(-10, 10).float()
    torch.testing.assert_close(shown, expected, atol=1e-4, rtol=1e-4)


def test_forecast_features_are_refused_in_day_ahead_mode():
    with pytest.raises(ValueError, match="forecast_features=true is for price_info=past"):
        BatteryMarketEnv(price_info="day_ahead", forecast_features=True)


@pytest.mark.parametrize(
    "options",
    [{}, {"price_info": "day_ahead", "window_features": True, "wear_cost": 0.02, "export": True}],
)
def test_afterstate_network_adds_the_envs_own_reward_to_a_learnt_afterstate_value(options):
    env = BatteryMarketEnv(batch_size=32, seed=5, reward="savings", **options)
    net = afterstate_q_network(env, [16])
    td = env.reset()
    reward, soc_after = net.rewards(td["observation"])
    for action in range(3):
        again = BatteryMarketEnv(batch_size=32, seed=5, reward="savings", **options)
        step = again.reset()
        step["action"] = torch.full((32,), action)
        step = again.step(step)
        torch.testing.assert_close(reward[:, action], step["next", "reward"][:, 0])
        torch.testing.assert_close(soc_after[:, action], step["next", "charge"][:, 0] / 10.0)
    # Q = r + W(afterstate): with W zeroed the values are the rewards
    for p in net.value.parameters():
        torch.nn.init.zeros_(p)
    torch.testing.assert_close(net(td["observation"]), reward)
    # W = m * A + s * B: with A = 1, B = 0 (the last bias) it is the price level m
    net.value[-1].bias.data = torch.tensor([1.0, 0.0])
    level = td["observation"][:, net.level_index] * 0.1
    torch.testing.assert_close(net(td["observation"]), reward + level.unsqueeze(-1))
    with pytest.raises(ValueError, match="env.reward=savings"):
        afterstate_q_network(BatteryMarketEnv(reward="scaled"), [16])


def test_segment_afterstate_value_is_piecewise_linear_in_the_charge_after():
    env = BatteryMarketEnv(batch_size=8, seed=0, reward="savings", price_info="day_ahead")
    net = afterstate_q_network(env, [16], segments=10)
    td = env.reset()
    reward, soc_after = net.rewards(td["observation"])
    for p in net.value.parameters():
        torch.nn.init.zeros_(p)
    # every segment worth the price level m: W = m * (charge after in kWh), plus a constant s
    bias = torch.zeros(22)
    bias[1:11] = 1.0  # A: the segments' values in units of m
    bias[11] = 1.0  # B: the constant in units of s
    net.value[-1].bias.data = bias
    obs = td["observation"]
    level, spread = obs[:, net.level_index] * 0.1, obs[:, net.level_index + 1] * 0.1
    expected = reward + level[:, None] * soc_after * 10.0 + spread[:, None]
    torch.testing.assert_close(net(obs), expected)
    # the charge now enters only through the charge after the action (the basis)
    torch.manual_seed(0)
    fresh = afterstate_q_network(env, [16], segments=10)
    moved = obs.clone()
    moved[:, net.charge_index] = 0.3
    assert torch.equal(
        fresh.afterstate_value(obs, soc_after), fresh.afterstate_value(moved, soc_after)
    )
    with pytest.raises(ValueError, match="segments=-1 is invalid"):
        afterstate_q_network(env, [16], segments=-1)


def _plan_case(options, hours_left):
    """A day-ahead plant's observation with the charge on the lattice and ``hours_left`` left."""
    env = BatteryMarketEnv(
        batch_size=6, seed=3, reward="savings", price_info="day_ahead", **options
    )
    td = env.reset()
    obs = td["observation"].clone()
    charges = torch.tensor([0.0, 1.0, 4.0, 7.0, 9.0, 10.0])  # on the lattice in float32
    obs[:, env.n_base_features] = charges / env.capacity
    obs[:, env.n_base_features + 1] = hours_left / env.hours
    return env, obs, charges


@pytest.mark.parametrize("options", [{}, {"wear_cost": 0.02, "export": True}])
def test_plan_network_is_the_exact_dp_where_the_episode_ends_inside_its_horizon(options):
    # 10 hours left: this one and 9 of the 24 published; the energy left then is worth nothing
    env, obs, charges = _plan_case(options, hours_left=10)
    net = afterstate_q_network(env, [16], plan=True)
    reward, _ = net.rewards(obs)
    level, spread = obs[:, net.level_index] * 0.1, obs[:, net.level_index + 1] * 0.1
    ahead = level[:, None] + spread[:, None] * obs[:, net.ahead_index : net.ahead_index + 24]
    prices = torch.cat([net.price(obs)[:, None], ahead], dim=-1).double()
    lattice = ChargeLattice(charges, env.dynamics, capacity=10.0, charge_rate=2.0)
    index, found = lattice.match(charges)
    assert bool(found.all())
    rows = torch.arange(6)
    kw = {"wear_cost": env.wear_cost, "grid_offset": 1.0, "live": torch.full((6,), 10)}
    best, _ = backward_induction(lattice, prices, **kw)
    q = net(obs)
    torch.testing.assert_close(q.amax(-1).double(), best[rows, index], atol=1e-4, rtol=1e-6)
    # each action: its reward plus the plan's value of the charge after it, from the next hour
    kw["live"] = kw["live"] - 1
    later, _ = backward_induction(lattice, prices[:, 1:], **kw)
    after = lattice.successor[rows, index]  # (6, 3)
    torch.testing.assert_close(
        q.double(), reward.double() + later.gather(1, after), atol=1e-4, rtol=1e-6
    )


def test_plan_network_learns_the_terminal_value_of_the_charge_left_after_its_horizon():
    env, obs, charges = _plan_case({}, hours_left=100)
    net = afterstate_q_network(env, [16], plan=True, segments=10, discount=0.9)
    for p in net.value.parameters():
        torch.nn.init.zeros_(p)
    net.value[-1].bias.data[1:11] = 1.0  # every 1 kWh segment is worth the price level m
    reward, _ = net.rewards(obs)
    level, spread = obs[:, net.level_index] * 0.1, obs[:, net.level_index + 1] * 0.1
    ahead = (
        level[:, None] + spread[:, None] * obs[:, net.ahead_index : net.ahead_index + 24]
    ).double()
    lattice = ChargeLattice(charges, env.dynamics, capacity=10.0, charge_rate=2.0)
    index, _ = lattice.match(charges)
    terminal = level[:, None].double() * lattice.charges.clamp(max=10.0)
    later, _ = backward_induction(lattice, ahead, grid_offset=1.0, terminal=terminal, discount=0.9)
    after = lattice.successor[torch.arange(6), index]
    q = net(obs)
    torch.testing.assert_close(
        q.double(), reward.double() + 0.9 * later.gather(1, after), atol=1e-4, rtol=1e-6
    )
    # the terminal value is learnt: its gradient is autograd's through the DP's max
    q.sum().backward()
    shortcut = net.value[-1].bias.grad.clone()
    assert shortcut[1:11].abs().sum() > 0
    net.zero_grad()
    term = net.terminal_value(obs).double()  # the same 51 lattice charges as every row's
    later, _ = backward_induction(lattice, ahead, grid_offset=1.0, terminal=term, discount=0.9)
    (reward.double() + 0.9 * later.gather(1, after)).sum().backward()
    torch.testing.assert_close(shortcut, net.value[-1].bias.grad)
    # an episode that ends exactly at the horizon's end (25 hours left) leaves energy worthless
    _, obs, _ = _plan_case({}, hours_left=25)
    zero = afterstate_q_network(env, [16], plan=True, segments=10, discount=0.9)
    for p in zero.value.parameters():
        torch.nn.init.zeros_(p)
    torch.testing.assert_close(net(obs), zero(obs))
    _, obs, _ = _plan_case({}, hours_left=26)
    gain = net(obs) - zero(obs)  # 26 hours left: the charge after the 24 h is worth m per kWh
    assert bool((gain >= -1e-6).all()) and bool((gain > 1e-2).any())


def test_plan_network_in_past_mode_plans_on_the_ridge_forecast_with_or_without_its_features():
    shown = BatteryMarketEnv(reward="savings", forecast_features=True, batch_size=4, seed=2)
    hidden = BatteryMarketEnv(reward="savings", batch_size=4, seed=2)
    a = afterstate_q_network(shown, [16], plan=True)
    b = afterstate_q_network(hidden, [16], plan=True)
    assert a.ahead_hours == 23 and b.ahead_hours == 23
    obs_a, obs_b = shown.reset()["observation"], hidden.reset()["observation"]
    torch.testing.assert_close(a.plan_value(obs_a), b.plan_value(obs_b))
    assert a(obs_a).shape == (4, 3)


# ------------------------------------------------------------------ the exact optimum
@pytest.mark.parametrize(
    ("export", "wear_cost"), [(False, 0.0), (True, 0.0), (False, 0.03), (True, 0.02)]
)
def test_backward_induction_matches_exhaustive_search(export, wear_cost):
    horizon = 7
    g = torch.Generator().manual_seed(int(export) * 10 + int(wear_cost * 100))
    prices = (torch.rand(5, horizon, generator=g, dtype=torch.float64) - 0.2) * 0.4
    starts = torch.tensor([0.0, 1.3, 4.0, 7.77, 10.0], dtype=torch.float64)

    def dynamics(charge, action):
        return battery_dynamics(
            charge,
            action,
            capacity=10.0,
            charge_rate=2.0,
            efficiency=0.9,
            base_load=1.0,
            export=export,
        )

    lattice = ChargeLattice(starts, dynamics, capacity=10.0, charge_rate=2.0)
    assert int(lattice.valid.sum(-1).max()) <= 102
    values, first = backward_induction(lattice, prices, wear_cost=wear_cost)
    index, found = lattice.match(starts)
    assert found.all()
    sequences = torch.tensor(list(itertools.product(range(3), repeat=horizon)))
    for p in range(len(starts)):
        charge = starts[p].expand(len(sequences)).clone()
        total = torch.zeros(len(sequences), dtype=torch.float64)
        for k in range(horizon):
            after, grid = dynamics(charge, sequences[:, k])
            total -= prices[p, k] * grid + wear_cost * (after - charge).abs()
            charge = after
        best = total.max()
        assert float(values[p, index[p]]) == pytest.approx(float(best), abs=1e-12)
        # the first action is one of the optimal sequences' first actions
        assert total[sequences[:, 0] == int(first[p, index[p]])].max() >= best - 1e-12


def test_lattice_of_incommensurate_parameters_is_refused():
    def dynamics(charge, action):
        return battery_dynamics(
            charge, action, capacity=10.0, charge_rate=2.0, efficiency=0.91371, base_load=1.0
        )

    with pytest.raises(ValueError, match="common step"):
        ChargeLattice(
            torch.tensor([3.0], dtype=torch.float64),
            dynamics,
            capacity=10.0,
            charge_rate=2.0,
            max_states=500,
        )


@pytest.fixture(scope="module")
def past_evaluation():
    env = BatteryMarketEnv(split="validation")
    policies = reference_policies(env)
    return env, policies, evaluate(policies, env, episodes=24, seed=1000, keep_trajectories=True)


@pytest.mark.slow
def test_optimum_is_the_best_on_every_week_and_its_value_is_its_return(past_evaluation):
    env, policies, evaluation = past_evaluation
    best = evaluation.results["optimal"].returns.double()
    for name, result in evaluation.results.items():
        assert (result.returns.double() <= best + 1e-4).all(), name
    optimum = MarketOptimal(env.with_batch(24))
    probe = env.with_batch(24)
    from rl4eng.seeding import derive_seed

    probe.set_seed(derive_seed(1000, "eval"))
    values = optimum.optimal_return(probe.reset())
    torch.testing.assert_close(values, best, rtol=0, atol=1e-3)


def test_baselines_are_ordered_as_measured_and_write_their_forecasts(past_evaluation):
    _, _, evaluation = past_evaluation
    summary = evaluation.summary()
    assert summary["hold"]["score"] == 0.0 and summary["optimal"]["score"] == 1.0
    assert set(summary) == {
        "hold", "rule", "rule_tuned", "mpc", "mpc_forecast", "random", "optimal"
    }  # fmt: skip
    for name in ("mpc", "mpc_forecast"):
        assert 0.0 < summary[name]["score"] < 1.0
        assert summary[name]["metrics"]["forecast_mae"] > 0.0
    assert "forecast_mae" not in summary["rule_tuned"]["metrics"]
    # the ridge forecast is better than yesterday's prices (on these weeks of 2023)
    mae = {n: summary[n]["metrics"]["forecast_mae"] for n in ("mpc", "mpc_forecast")}
    assert mae["mpc_forecast"] < mae["mpc"]


def test_mpc_that_knows_the_whole_episode_is_the_optimum():
    # One-day episodes in day_ahead mode: the MPC knows every price of the episode.
    env = BatteryMarketEnv(split="validation", days=1, price_info="day_ahead", mpc_horizon=24)
    mpc = MPCPolicy(
        env, published_forecast, horizon=24, in_keys=["price", "price_history", "price_ahead"]
    )
    result = evaluate({"mpc": mpc, "optimal": MarketOptimal(env)}, env, episodes=32)
    torch.testing.assert_close(result.results["mpc"].returns, result.results["optimal"].returns)


def test_naive_forecast_is_yesterdays_prices():
    env = BatteryMarketEnv(batch_size=3, seed=1)
    td = env.reset()
    forecast = naive_forecast(td, 30)
    index = env.start + env.step_count
    series = env.series_prices
    assert torch.equal(forecast[:, 0], series[index])
    for k in (1, 5, 23, 24, 29):
        back = k - 24 * -(-k // 24)
        assert torch.equal(forecast[:, k], series[index + back]), k


# ------------------------------------------------------------------ baselines tuned on train only
@pytest.mark.slow
def test_baselines_are_tuned_on_the_train_split_whatever_split_is_judged():
    plant = get_plant("battery_market")
    on_test = plant.baselines(BatteryMarketEnv(split="test"), tune_seed=7)
    on_val = plant.baselines(BatteryMarketEnv(split="validation"), tune_seed=7)
    assert on_test["rule_tuned"].tuning.params == on_val["rule_tuned"].tuning.params
    assert torch.equal(
        on_test["mpc_forecast"].forecast.weights, on_val["mpc_forecast"].forecast.weights
    )
    spain = plant.baselines(BatteryMarketEnv(region="ES", split="test"), tune_seed=7)
    frozen = plant.baselines(
        BatteryMarketEnv(region="ES", split="test"),
        tune_seed=7,
        tuned_on=BatteryMarketEnv(split="test"),
    )
    assert frozen["rule_tuned"].tuning.params == on_test["rule_tuned"].tuning.params
    assert spain["rule_tuned"].tuning.params != on_test["rule_tuned"].tuning.params


def test_day_ahead_baselines_include_the_ranking_rule():
    env = BatteryMarketEnv(split="validation", price_info="day_ahead")
    names = set(get_plant("battery_market").baselines(env, tune_seed=1))
    assert names == {"hold", "rule", "rule_tuned", "ranking", "mpc", "random"}


def test_eval_params_judge_on_validation_then_test():
    plant = get_plant("battery_market")
    params = {"name": "battery_market", "split": "train", "region": "ES"}
    assert plant.eval_params(params, "periodic") == {**params, "split": "validation"}
    assert plant.eval_params(params, "final") == {**params, "split": "test"}


def test_savings_and_scaled_rewards_keep_every_metric_and_the_optimal_schedule():
    envs = {
        r: BatteryMarketEnv(split="validation", reward=r) for r in ("cost", "savings", "scaled")
    }
    rule = get_plant("battery_market").baselines(envs["cost"], tune_seed=1)["rule"]
    results = {}
    for reward, env in envs.items():
        results[reward] = evaluate({"rule": rule, "optimal": MarketOptimal(env)}, env, episodes=8)
    cost, savings, scaled = (results[r] for r in ("cost", "savings", "scaled"))
    for name in ("rule", "optimal"):
        for key in cost.results[name].metrics:
            a, b, c = (x.results[name].metrics[key] for x in (cost, savings, scaled))
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-4)
            torch.testing.assert_close(a, c, rtol=1e-5, atol=1e-4)
    # savings = -cost + the base load's cost; scaled = savings / the episode's price level
    probe = envs["scaled"].with_batch(8)
    from rl4eng.seeding import derive_seed

    probe.set_seed(derive_seed(1000, "eval"))
    probe.reset()
    scale = probe.episode_scale().double()
    torch.testing.assert_close(
        scaled.results["optimal"].returns.double() * scale,
        savings.results["optimal"].returns.double(),
        rtol=1e-5,
        atol=1e-5,
    )
    assert not torch.allclose(cost.results["rule"].returns, savings.results["rule"].returns)
    plant = get_plant("battery_market")
    assert plant.eval_params({"reward": "scaled"}, "final")["reward"] == "savings"


def test_trajectory_figure_is_written(past_evaluation, tmp_path):
    env, policies, evaluation = past_evaluation
    trajectories = {n: r.trajectory for n, r in evaluation.results.items()}
    alive = {n: r.alive for n, r in evaluation.results.items()}
    paths = get_plant("battery_market").plot_trajectories(
        env.with_batch(1), trajectories, alive, tmp_path, policies=policies
    )
    assert [p.name for p in paths] == ["trajectories.png"] and paths[0].stat().st_size > 10_000


def test_gymnasium_env_passes_check_env():
    gymnasium = pytest.importorskip("gymnasium")
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make("rl4eng/BatteryMarket-v0", price_info="day_ahead")
    check_env(env.unwrapped, skip_render_check=True)
    observation, _ = env.reset(seed=0)
    assert env.observation_space.contains(observation)


# ------------------------------------------------------------------ the commands
TINY = [
    "algo.total_frames=2000",
    "algo.eval_interval=1024",
    "eval.episodes=8",
    "periodic_eval_episodes=4",
    "eval.plots=false",
    "progress=false",
]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A tiny DQN run on DE-LU through ``python -m rl4eng.train`` (in-process): its folder."""
    import json
    import sys

    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.hydra_config import HydraConfig

    from rl4eng import train as train_cli

    out = tmp_path_factory.mktemp("market_dqn")
    argv = sys.argv
    sys.argv = ["rl4eng.train", "env=battery_market", "algo=dqn", *TINY, f"hydra.run.dir={out}"]
    try:
        train_cli.main()
    except SystemExit as exc:
        assert not exc.code, exc.code
    finally:
        sys.argv = argv
        HydraConfig.instance().cfg = None
        GlobalHydra.instance().clear()
    return out, json.loads((out / "results.json").read_text())


@pytest.mark.slow
def test_final_table_of_a_run_is_on_the_test_split_and_says_so(tiny_run):
    out, results = tiny_run
    assert results["env_params"]["split"] == "train"
    assert results["eval_env_params"]["split"] == "test"
    assert "test split (2024-01-01..2024-12-31) of DE-LU" in results["optimal_note"]
    assert "test split" in (out / "comparison.md").read_text()


@pytest.mark.slow
def test_checkpoint_judged_out_of_region_on_its_test_year(tiny_run, tmp_path, run_main):
    import json

    from rl4eng import evaluate as ev_cli

    out, results = tiny_run
    args = [f"checkpoint={out}", "eval.episodes=8", "eval.plots=false"]
    assert run_main(ev_cli.main, "rl4eng.evaluate", [*args, f"hydra.run.dir={tmp_path / 'a'}"]) == 0
    same = json.loads((tmp_path / "a" / "results.json").read_text())
    assert same["env_params"]["split"] == "test" and same["env_changed"] == {}
    assert same["policies"]["dqn"]["returns"] == results["policies"]["dqn"]["returns"]
    spain = [*args, "env.region=ES", f"hydra.run.dir={tmp_path / 'b'}"]
    assert run_main(ev_cli.main, "rl4eng.evaluate", spain) == 0
    judged = json.loads((tmp_path / "b" / "results.json").read_text())
    assert judged["env_params"]["region"] == "ES" and judged["env_params"]["split"] == "test"
    assert judged["env_changed"] == {"region": ["DE-LU", "ES"]}
    assert {"rule_tuned_frozen", "mpc_forecast_frozen"} <= set(judged["policies"])
    assert "ranking_frozen" not in judged["policies"]  # a day_ahead baseline: not in past mode


def test_plan_state_values_are_one_more_hour_of_the_exact_dp_for_every_charge():
    env, obs, _ = _plan_case({"wear_cost": 0.02}, hours_left=100)
    net = afterstate_q_network(env, [16], plan=True, discount=0.95)
    torch.nn.init.normal_(net.value[-1].weight, std=0.3)  # a learnt terminal value, not zero
    level, spread = obs[:, net.level_index] * 0.1, obs[:, net.level_index + 1] * 0.1
    ahead = level[:, None] + spread[:, None] * obs[:, net.ahead_index : net.ahead_index + 24]
    prices = torch.cat([net.price(obs)[:, None], ahead], dim=-1).double()
    rows = _Rows(net, 6)
    terminal = net.terminal_value(obs).double().detach()
    values, _ = backward_induction(
        rows, prices, wear_cost=0.02, grid_offset=1.0, terminal=terminal, discount=0.95
    )
    with torch.no_grad():
        torch.testing.assert_close(net.state_values(obs), values)
    assert net.horizon_gap == 25


def test_plan_hours_plans_fewer_hours_and_refuses_more_than_the_observation_holds():
    env, obs, _ = _plan_case({}, hours_left=100)
    short = afterstate_q_network(env, [16], plan=True, hours=23)
    assert short.ahead_hours == 23 and short.horizon_gap == 24
    level, spread = obs[:, short.level_index] * 0.1, obs[:, short.level_index + 1] * 0.1
    ahead = level[:, None] + spread[:, None] * obs[:, short.ahead_index : short.ahead_index + 23]
    prices = torch.cat([short.price(obs)[:, None], ahead], dim=-1).double()
    values, _ = backward_induction(_Rows(short, 6), prices, grid_offset=1.0)
    with torch.no_grad():  # the untrained network: the plain 24 h DP, energy left worth nothing
        torch.testing.assert_close(short.state_values(obs), values)
    with pytest.raises(ValueError, match="algo.model_kwargs.hours=25 is more than the 24 hours"):
        afterstate_q_network(env, [16], plan=True, hours=25)
    past = BatteryMarketEnv(reward="savings", batch_size=2, seed=1)
    with pytest.raises(ValueError, match="more than the 23 hours ahead"):
        afterstate_q_network(past, [16], plan=True, hours=24)


def test_terminal_td_reaches_every_charge_where_the_dqn_loss_reaches_only_path_ends():
    env, obs, _ = _plan_case({}, hours_left=100)
    net = afterstate_q_network(env, [16], plan=True)
    # the untrained plan empties the battery by its horizon's end: the DQN loss's gradient
    # reaches the terminal value of an empty battery only, not what a kWh left is worth
    net(obs).sum().backward()
    assert net.value[-1].bias.grad[1:11].abs().sum() == 0  # the segments' values (in m)
    net.zero_grad()
    later = obs.clone()
    later[:, net.left_index] -= net.horizon_gap / env.hours
    with torch.no_grad():
        target = net.state_values(later)
    assert bool((target[:, -1] > target[:, 0]).all())  # a full battery is worth more there
    net.terminal_td_loss(obs, target).backward()
    assert bool((net.value[-1].bias.grad[1:11].abs() > 0).all())


def _terminal_td_agent(**overrides):
    env = BatteryMarketEnv(batch_size=3, seed=4, reward="savings", price_info="day_ahead")
    cfg = DQNConfig(
        hidden=[16],
        buffer_size=256,
        batch_size=8,
        model="afterstate_plan",
        model_kwargs={"terminal_td": True, "hours": 3},
        gamma=1.0,
        **overrides,
    )
    return env, DQNAgent(env, cfg, device="cpu")


def _steps(first, count, envs=3, traj=None):
    """A collector-like batch ``(envs, count)``: observation entry 0 counts the steps."""
    step = torch.arange(first, first + count, dtype=torch.float32).expand(envs, count)
    obs = step.unsqueeze(-1).expand(envs, count, 5).clone()
    obs[..., 1] = torch.arange(envs, dtype=torch.float32)[:, None]  # which env
    ids = torch.zeros(envs, count, dtype=torch.int64) if traj is None else traj
    return TensorDict(
        {"observation": obs, ("collector", "traj_ids"): ids}, batch_size=[envs, count]
    )


def test_terminal_td_pairs_each_step_with_the_one_its_horizon_ends_at_across_batches(tmp_path):
    _, agent = _terminal_td_agent()
    terminal_td = agent.auxiliary
    gap = terminal_td.network.horizon_gap
    assert gap == 4
    terminal_td.remember(_steps(0, 3))  # too short for a pair yet
    assert len(terminal_td.buffer) == 0
    traj = torch.zeros(3, 6, dtype=torch.int64)
    traj[2, 2:] = 7  # env 2 starts a new episode at step 5
    terminal_td.remember(_steps(3, 6, traj=traj))
    pairs = terminal_td.buffer[: len(terminal_td.buffer)]
    early, later = pairs["observation"], pairs["later"]
    torch.testing.assert_close(later[:, 0] - early[:, 0], torch.full_like(later[:, 0], gap))
    torch.testing.assert_close(later[:, 1], early[:, 1])  # the same env
    # envs 0 and 1: steps 0..4 pair with 4..8; env 2 only step 0 (1..4 -> 5..8 cross its reset)
    assert early[early[:, 1] == 2, 0].tolist() == [0.0]
    assert len(terminal_td.buffer) == 11
    # the pairs and the waiting steps go into a checkpoint (weights_only) and come back
    torch.save(agent.extra_state(), tmp_path / "extra.pt")
    fresh = _terminal_td_agent()[1]
    fresh.load_extra_state(torch.load(tmp_path / "extra.pt", weights_only=True))
    assert len(fresh.auxiliary.buffer) == 11
    assert torch.equal(fresh.auxiliary.recent["observation"], terminal_td.recent["observation"])


def test_terminal_td_agent_trains_and_reports_its_loss():
    env, agent = _terminal_td_agent(learning_starts=0, updates_per_batch=2)
    collector = Collector(
        env, agent.collection_policy, frames_per_batch=24, total_frames=48, device="cpu"
    )
    before = [p.detach().clone() for p in agent.loss.value_network_params.values(True, True)]
    for frames, batch in enumerate(collector, start=1):
        agent.remember(batch)
        out = agent.update(batch, 24 * frames)
    collector.shutdown()
    assert out["loss_terminal_td"] > 0 and len(agent.auxiliary.buffer) > 0
    after = list(agent.loss.value_network_params.values(True, True))
    assert any(not torch.equal(a, b) for a, b in zip(after, before, strict=True))
