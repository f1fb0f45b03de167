"""Tests of the dynamic-programming optima: brute force, refinement, rollouts, batches, errors."""

from __future__ import annotations

import itertools

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

from rl4eng.plants import PLANTS, BatteryEnv, GridWorldEnv, TankLevelEnv, make_env, plant_of
from rl4eng.plants.battery.optimal import BatteryOptimal
from rl4eng.plants.gridworld.env import gridworld_dynamics
from rl4eng.plants.gridworld.optimal import GridWorldOptimal
from rl4eng.plants.tank.optimal import TankOptimal


def make_optimal(env):
    """The optimum the plant of ``env`` declares."""
    return plant_of(env).optimum(env)


def rollout_returns(env, policy) -> torch.Tensor:
    """Return (float64, shape ``batch``) of the first episode of every plant after ``env.reset()``.

    A plain loop rather than ``env.rollout``, so that rewards after a plant's first ``done`` (the
    grid world ends early and would be auto-reset) are masked explicitly.
    """
    td = env.reset()
    total = torch.zeros(env.batch_size, dtype=torch.float64)
    alive = torch.ones(env.batch_size, dtype=torch.bool)
    for _ in range(env.max_steps):
        td = env.step(policy(td))
        total += torch.where(alive, td["next", "reward"][..., 0].double(), 0.0)
        alive &= ~td["next", "done"][..., 0]
        td = step_mdp(td, keep_other=True)
    return total


def reset_values(env, policy) -> torch.Tensor:
    """``optimal_return`` of the starts that a re-seeded ``env.reset()`` will draw again."""
    env.set_seed(1234)
    value = policy.optimal_return(env.reset())
    env.set_seed(1234)
    return value


# ---------------------------------------------------------------------------------- registry
def test_registry_covers_every_env():
    for plant in PLANTS.values():
        env = plant.env_cls()
        assert hasattr(plant.optimum(env), "optimal_return"), plant.name
    assert isinstance(make_optimal(make_env("gridworld")), GridWorldOptimal)
    assert isinstance(make_optimal(make_env("battery")), BatteryOptimal)
    assert isinstance(make_optimal(make_env("tank", action_mode="discrete")), TankOptimal)


# ---------------------------------------------------------------------------------- grid world
def test_gridworld_default_optimum_is_six_steps_to_the_goal():
    env = GridWorldEnv(batch_size=1)
    policy = make_optimal(env)
    value = reset_values(env, policy)
    assert value.item() == pytest.approx(5 * -0.1 + 10, abs=1e-6)
    assert rollout_returns(env, policy).item() == pytest.approx(9.5, abs=1e-5)
    # the tie between "up" and "right" at (0, 0) goes to the lowest index
    assert policy.act(env.reset()).item() == 0


def _enumerated_optimum(env: GridWorldEnv, cells: torch.Tensor, horizon: int) -> torch.Tensor:
    """Best return over all 4**horizon action sequences from each cell (episode ends at goal/pit)."""
    sequences = torch.tensor(list(itertools.product(range(4), repeat=horizon)))
    position = cells[:, None, :].expand(-1, len(sequences), 2)
    total = torch.zeros(position.shape[:2], dtype=torch.float64)
    alive = torch.ones(position.shape[:2], dtype=torch.bool)
    for t in range(horizon):
        position = gridworld_dynamics(position, sequences[:, t].expand(len(cells), -1), env.size)
        reward, ends = env.outcome(position)
        total += torch.where(alive, reward.double(), 0.0)
        alive &= ~ends
    return total.amax(dim=-1)


@pytest.mark.parametrize(
    "params",
    [
        {"max_steps": 6},
        {"max_steps": 4},  # the goal is out of reach from (0, 0)
        {"max_steps": 5, "step_reward": 1.0},  # wandering pays: the step cap binds
        {"max_steps": 6, "size": 3, "goal": (0, 2), "pit": (1, 2), "step_reward": -1.0},
    ],
)
def test_gridworld_matches_exhaustive_search_from_every_cell(params):
    env = GridWorldEnv(batch_size=1, **params)
    policy = GridWorldOptimal(env)
    index = torch.arange(env.size**2)
    cells = torch.stack([index % env.size, index // env.size], dim=-1)
    _, absorbing = env.outcome(cells)
    cells = cells[~absorbing]
    for steps_left in (1, env.max_steps):
        td = TensorDict(
            position=cells,
            step_count=torch.full((len(cells), 1), env.max_steps - steps_left),
            batch_size=[len(cells)],
        )
        expected = _enumerated_optimum(env, cells, steps_left)
        torch.testing.assert_close(policy.optimal_return(td), expected, atol=1e-9, rtol=0)


def test_gridworld_rollout_matches_optimal_return_from_another_start():
    env = GridWorldEnv(batch_size=3, start=(3, 0), pit=(2, 2), max_steps=20)
    policy = make_optimal(env)
    value = reset_values(env, policy)
    torch.testing.assert_close(rollout_returns(env, policy), value, atol=1e-5, rtol=0)


# ---------------------------------------------------------------------------------- battery
def _exhaustive_battery_optimum(env: BatteryEnv, starts: torch.Tensor) -> torch.Tensor:
    """Best return over all 3**hours action sequences from each start charge (float64)."""
    sequences = torch.tensor(list(itertools.product(range(3), repeat=env.hours)))
    prices = env.price_at(torch.arange(env.hours)).double()
    charge = starts[:, None].expand(-1, len(sequences)).clone()
    total = torch.zeros_like(charge)
    for hour in range(env.hours):
        charge, grid = env.dynamics(charge, sequences[:, hour].expand(len(starts), -1))
        total -= prices[hour] * grid
    return total.amax(dim=-1)


def test_battery_matches_exhaustive_search_over_8_hours():
    generator = torch.Generator().manual_seed(7)
    prices = (0.02 + 0.2 * torch.rand(8, generator=generator, dtype=torch.float64)).tolist()
    env = BatteryEnv(hours=8, prices=prices, batch_size=1)
    policy = BatteryOptimal(env)
    random_starts = 10 * torch.rand(5, generator=generator, dtype=torch.float64)
    starts = torch.cat(
        [torch.tensor([0.0, 1.0, 2.0, 8.2, 10.0], dtype=torch.float64), random_starts]
    )
    td = TensorDict(
        charge=starts.unsqueeze(-1),
        hour=torch.zeros(len(starts), 1, dtype=torch.int64),
        batch_size=[len(starts)],
    )
    expected = _exhaustive_battery_optimum(env, starts)
    torch.testing.assert_close(policy.optimal_return(td), expected, atol=1e-6, rtol=0)

    # Following the policy's own actions (float64, so exactly on the table) realises the optimum.
    charge, total = starts.clone(), torch.zeros_like(starts)
    for hour in range(env.hours):
        state = TensorDict(
            charge=charge.unsqueeze(-1),
            hour=torch.full((len(starts), 1), hour),
            batch_size=[len(starts)],
        )
        charge, grid = env.dynamics(charge, policy.act(state))
        total -= env.price_at(torch.tensor(hour)).double() * grid
    torch.testing.assert_close(total, expected, atol=1e-6, rtol=0)


def test_battery_rollout_matches_optimal_return_and_beats_holding():
    env = BatteryEnv(batch_size=64, seed=3)
    policy = make_optimal(env)
    value = reset_values(env, policy)
    solves = policy.n_solves
    realised = rollout_returns(env, policy)
    # the float32 env stays within the matching tolerance of the float64 table: no re-solve
    assert policy.n_solves == solves
    # the float32 env rounds each of 24 rewards at about 1e-8 $
    torch.testing.assert_close(realised, value, atol=1e-5, rtol=0)
    hold_cost = sum(env.prices_list)
    assert hold_cost == pytest.approx(1.99, abs=0.005)
    assert -realised.mean().item() < 0.9 * hold_cost


def test_battery_adds_unseen_states_as_seeds():
    env = BatteryEnv(batch_size=4)
    policy = BatteryOptimal(env)  # env not reset: seeded with empty batteries only
    td = TensorDict(
        charge=torch.tensor([[3.3], [7.7]]), hour=torch.tensor([[0], [5]]), batch_size=[2]
    )
    solves = policy.n_solves
    first = policy.optimal_return(td)
    assert policy.n_solves == solves + 1
    torch.testing.assert_close(policy.optimal_return(td), first)
    assert policy.n_solves == solves + 1  # now in the table


def test_battery_tie_rule_and_last_hour():
    env = BatteryEnv(batch_size=1)
    policy = BatteryOptimal(env)
    last = env.hours - 1
    td = TensorDict(
        charge=torch.tensor([[0.0], [5.0], [5.0]]),
        hour=torch.tensor([[last], [last], [env.hours]]),
        batch_size=[3],
    )
    # empty battery: hold and discharge tie, the lower index (hold) wins; a full one sells; past
    # the day's end there is nothing to gain (value 0, hold).
    assert policy.act(td).tolist() == [1, 2, 1]
    assert policy.optimal_return(td)[2].item() == 0.0


# ---------------------------------------------------------------------------------- tank
@pytest.mark.parametrize("start", [1.0, 4.2, 5.0, 8.7])
def test_tank_short_horizon_matches_enumeration_of_all_flow_sequences(start):
    sequences = torch.tensor(list(itertools.product(range(5), repeat=3)))
    env = TankLevelEnv(
        max_steps=3,
        action_mode="discrete",
        init_level_low=start,
        init_level_high=start,
        batch_size=len(sequences),
    )
    td = env.reset()
    best = torch.zeros(len(sequences), dtype=torch.float64)
    for t in range(3):
        td["action"] = sequences[:, t]
        td = env.step(td)
        best += td["next", "reward"][..., 0].double()
        td = step_mdp(td, keep_other=True)
    best = best.max().item()

    policy = TankOptimal(env)
    realised = rollout_returns(env, policy)
    assert realised[0].item() == pytest.approx(best, rel=1e-3)
    assert policy.optimal_return(env.reset())[0].item() == pytest.approx(best, rel=1e-3)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["continuous", "discrete"])
def test_tank_grid_refinement_changes_the_mean_optimum_by_under_0_1_percent(mode):
    env = TankLevelEnv(action_mode=mode, batch_size=64, seed=5)
    coarse = TankOptimal(env)
    fine = TankOptimal(env, n_levels=2 * coarse.n_levels - 1, n_inflows=2 * 201 - 1)
    start = env.reset()
    coarse_mean = coarse.optimal_return(start).mean().item()
    fine_mean = fine.optimal_return(start).mean().item()
    assert abs(fine_mean - coarse_mean) < 1e-3 * abs(fine_mean)


@pytest.mark.parametrize(
    ("mode", "params"),
    [
        ("continuous", {}),
        ("discrete", {}),
        ("continuous", {"setpoint_steps": [[50, 7.0]], "max_steps": 80}),
    ],
)
def test_tank_rollout_return_matches_optimal_return(mode, params):
    """The realised return equals ``optimal_return`` to 0.1 % per plant.

    The policy maximises exactly the Q-values behind ``optimal_return``, so only the linear
    interpolation of ``V_{t+1}`` between level nodes separates the two; measured gaps are below
    5e-4 relative (continuous, 5 mm grid) and 2e-4 (discrete, 1.25 mm grid).
    """
    env = TankLevelEnv(action_mode=mode, batch_size=64, seed=11, **params)
    policy = make_optimal(env)
    value = reset_values(env, policy)
    realised = rollout_returns(env, policy)
    torch.testing.assert_close(realised, value, rtol=1e-3, atol=1e-6)


def test_tank_optimum_beats_the_chapters_pid_mse_from_level_2():
    env = TankLevelEnv(init_level_low=2.0, init_level_high=2.0, batch_size=1)
    trajectory = env.rollout(
        max_steps=env.max_steps, policy=make_optimal(env), break_when_any_done=False
    )
    alive = torch.ones(trajectory.batch_size, dtype=torch.bool)
    mse = env.episode_metrics(trajectory, alive)["mse"].item()
    assert mse < 0.2677 - 0.05  # the chapter's PID (Kp 0.8, Ki 0.1, Kd 0.2) gets 0.2677


# ---------------------------------------------------------------------------------- interface
ENV_CASES = [
    ("gridworld", {}),
    ("battery", {}),
    ("tank", {"action_mode": "continuous"}),
    ("tank", {"action_mode": "discrete"}),
]


@pytest.mark.parametrize("batch_size", [1, 64, (2, 3)])
@pytest.mark.parametrize(("name", "params"), ENV_CASES)
def test_any_batch_size_and_only_physical_keys(name, params, batch_size):
    env = make_env(name, batch_size=batch_size, **params)
    # solved on a batch-1 env, used on any other batch
    policy = make_optimal(make_env(name, batch_size=1, **params))
    td = env.reset()
    action = policy.act(td.exclude("observation", "state"))  # an oracle of the physics
    assert action.dtype == env.action_spec.dtype
    assert action.shape == env.action_spec.shape
    assert env.action_spec.is_in(action)
    assert policy.optimal_return(td).shape == env.batch_size
    env.step(policy(td))


def test_noisy_tank_is_rejected_unless_read_as_an_oracle():
    env = TankLevelEnv(measurement_noise_std=0.1)
    with pytest.raises(ValueError, match="deterministic tank only"):
        TankOptimal(env)
    # The plant's declared optimum then reads the true level, and says it is an oracle.
    plant = plant_of(env)
    optimum = plant.optimum(env)
    assert isinstance(optimum, TankOptimal) and optimum.oracle
    assert not plant.optimum_is_exact(env) and "stochastic" in plant.optimum_note(env)
    assert plant.optimum_label(env) == "optimal (oracle: reads the true level)"


def test_disturbed_tank_is_solved_by_stochastic_dp():
    # An inflow disturbance leaves the level observed: the stochastic DP is its optimum.
    env = TankLevelEnv(inflow_disturbance_std=0.05)
    plant = plant_of(env)
    assert isinstance(plant.optimum(env), TankOptimal)
    assert plant.optimum_is_exact(env) and plant.optimum_note(env) is None


def test_wrong_env_and_unknown_name_are_rejected():
    with pytest.raises(ValueError, match="needs a tank env"):
        TankOptimal(BatteryEnv())
    with pytest.raises(ValueError, match="needs a battery env"):
        BatteryOptimal(GridWorldEnv())
    with pytest.raises(ValueError, match="needs a gridworld env"):
        GridWorldOptimal(TankLevelEnv())

    class Unknown:
        name = "reactor"

    with pytest.raises(ValueError, match="unknown env 'reactor'"):
        plant_of(Unknown())
    with pytest.raises(ValueError, match="n_levels"):
        TankOptimal(TankLevelEnv(), n_levels=1)
