"""Tests of the generic controllers of rl4eng.control: the DP optimum, PID, tuner and MPC."""

from __future__ import annotations

import pytest
import torch

from rl4eng.config import EVAL_SEED
from rl4eng.control.dp import TooManyStatesError, refine_check, solve
from rl4eng.control.model import StepModel
from rl4eng.evaluate import evaluate
from rl4eng.plants import TankLevelEnv
from rl4eng.plants.tank.optimal import TankOptimal
from rl4eng.seeding import derive_seed

pytestmark = pytest.mark.usefixtures("one_thread")


def tank_model(env: TankLevelEnv) -> StepModel:
    """The chapter tank as a StepModel: its own dynamics and reward, the setpoint schedule by t."""
    schedule = env.setpoint_schedule.to(torch.float64)

    def step(state, action, t):
        inflow = action[:, 0]
        level = env.dynamics(state[:, 0], inflow)
        return level.unsqueeze(-1), env.reward_of(level, inflow, schedule[t])

    discrete = env.action_mode == "discrete"
    return StepModel(
        state_names=("level",),
        state_low=torch.tensor([0.0]),
        state_high=torch.tensor([env.level_max]),
        action_low=torch.tensor([0.0]),
        action_high=torch.tensor([env.max_inflow]),
        horizon=env.max_steps,
        step=step,
        action_values=env.flow_rates.to(torch.float64).unsqueeze(-1) if discrete else None,
        time_invariant=bool((schedule == schedule[0]).all()),
    )


def eval_starts(env, episodes: int = 200):
    """The tensordict of the standard evaluation starts (those ``evaluate`` judges on)."""
    eval_env = env.with_batch(episodes, seed=0)
    eval_env.set_seed(derive_seed(EVAL_SEED, "eval"))
    return eval_env.reset()


# ---------------------------------------------------------------------------------- DP
@pytest.mark.parametrize("mode", ["continuous", "discrete"])
def test_dp_is_the_tank_dp_on_the_same_grids(mode):
    """Same grids, same algorithm: the generic DP's values and actions are the tank optimum's."""
    env = TankLevelEnv(action_mode=mode)
    reference = TankOptimal(env, n_levels=201, n_inflows=21)
    solution = solve(tank_model(env), 201, action_points=21)
    td = eval_starts(env, 50)
    policy = solution.policy(env)
    assert torch.allclose(policy.optimal_return(td), reference.optimal_return(td), atol=1e-9)
    assert torch.equal(policy.act(td.clone()), reference.act(td.clone()))


@pytest.mark.slow
@pytest.mark.parametrize(("mode", "points"), [("continuous", 2001), ("discrete", 8001)])
def test_dp_optimum_equals_the_tank_dp_to_1e4(mode, points):
    """The issue's target: the tank's optimum from its StepModel is today's tank DP to 1e-4."""
    env = TankLevelEnv(action_mode=mode)
    reference = TankOptimal(env)
    generic = solve(tank_model(env), points).policy(env)
    result = evaluate({"tank": reference, "generic": generic}, env).summary()
    tank_return, generic_return = result["tank"]["return_mean"], result["generic"]["return_mean"]
    assert abs(generic_return - tank_return) <= 1e-4 * abs(tank_return)
    td = eval_starts(env)
    expected = reference.optimal_return(td).mean()
    assert abs(generic.optimal_return(td).mean() - expected) <= 1e-4 * abs(expected)


def test_dp_of_a_time_varying_model_follows_the_setpoint_steps():
    """Without time invariance the transitions are recomputed per step (a setpoint step here)."""
    env = TankLevelEnv(setpoint_steps=[[50, 7.0]])
    model = tank_model(env)
    assert not model.time_invariant
    reference = TankOptimal(env, n_levels=101, n_inflows=11)
    solution = solve(model, 101, action_points=11)
    td = eval_starts(env, 20)
    assert torch.allclose(solution.policy(env).optimal_return(td), reference.optimal_return(td))


def _separable_model(points: int) -> tuple[StepModel, StepModel]:
    """Two independent discrete tanks as one 2-D model, and one of them as a 1-D model."""
    env = TankLevelEnv(action_mode="discrete", max_steps=20)
    single = tank_model(env)
    rates = env.flow_rates.to(torch.float64)
    pairs = torch.cartesian_prod(rates, rates)

    def step(state, action, t):
        first, r1 = single.step(state[:, :1], action[:, :1], t)
        second, r2 = single.step(state[:, 1:], action[:, 1:], t)
        return torch.cat([first, second], dim=-1), r1 + r2

    double = StepModel(
        state_names=("level_1", "level_2"),
        state_low=torch.zeros(2),
        state_high=torch.full((2,), env.level_max),
        action_low=torch.zeros(2),
        action_high=torch.full((2,), env.max_inflow),
        horizon=20,
        step=step,
        action_values=pairs,
        time_invariant=True,
    )
    return single, double


def test_dp_in_two_dimensions_is_exact_on_a_separable_plant():
    """Two independent tanks: V(h1, h2) = V(h1) + V(h2), and bilinear reads preserve that sum."""
    single, double = _separable_model(41)
    one = solve(single, 41)
    two = solve(double, 41)
    levels = torch.rand(64, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 10
    for t in (0, 7, 19):
        expected = one.value(levels[:, :1], t) + one.value(levels[:, 1:], t)
        assert torch.allclose(two.value(levels, t), expected, atol=1e-9)
    value, action, index = two.lookahead(levels, 0)
    v1, a1, _ = one.lookahead(levels[:, :1], 0)
    v2, a2, _ = one.lookahead(levels[:, 1:], 0)
    assert torch.allclose(value, v1 + v2, atol=1e-9)
    assert torch.equal(action, torch.cat([a1, a2], dim=-1))
    assert torch.equal(two.actions[index], action)


def test_refine_check_says_exact_only_when_halving_the_step_moves_little():
    env = TankLevelEnv(max_steps=30)
    model = tank_model(env)
    starts = eval_starts(env, 50)["level"].double()
    optimum = solve(model, 101, action_points=21).mean_return(starts)
    # A reference far below the optimum: the grid's change is a small share of the gap.
    far = refine_check(model, starts, optimum - 100.0, 101, action_points=21)
    assert far.exact and far.label == "exact"
    assert far.points == (101,) and far.optimum == pytest.approx(optimum)
    assert far.change == pytest.approx(abs(far.refined - far.optimum))
    assert far.change > 0
    # A reference close to it: the same change is too large a share; the label says how large.
    near = refine_check(model, starts, optimum - 0.5 * far.change / 1e-3, 101, action_points=21)
    assert not near.exact
    assert near.label == f"DP on a 101-point grid, within {near.change:.3g}"


def test_dp_refuses_more_than_two_state_dimensions():
    model = StepModel(
        state_names=("x", "y", "z"),
        state_low=torch.zeros(3),
        state_high=torch.ones(3),
        action_low=torch.zeros(1),
        action_high=torch.ones(1),
        horizon=5,
        step=lambda s, a, t: (s, a[:, 0]),
    )
    with pytest.raises(TooManyStatesError, match="at most 2 dimensions.*x, y, z.*no optimum"):
        solve(model, 11)
    with pytest.raises(TooManyStatesError):
        refine_check(model, torch.zeros(4, 3), -1.0, 11)


def test_dp_checks_its_grid_and_the_env():
    env = TankLevelEnv()
    with pytest.raises(ValueError, match="points=1 is invalid"):
        solve(tank_model(env), 1)
    with pytest.raises(ValueError, match="action_points=1 is invalid"):
        solve(tank_model(env), 11, action_points=1)
    solution = solve(tank_model(env), 11, action_points=3)
    with pytest.raises(ValueError, match="env's action spec is discrete"):
        solution.policy(TankLevelEnv(action_mode="discrete"))


def test_step_model_checks_its_fields():
    good = {
        "state_names": ("level",),
        "state_low": torch.tensor([0.0]),
        "state_high": torch.tensor([10.0]),
        "action_low": torch.tensor([0.0]),
        "action_high": torch.tensor([2.0]),
        "horizon": 10,
        "step": lambda s, a, t: (s, a[:, 0]),
    }
    assert StepModel(**good).n_state == 1
    for change, match in [
        ({"state_high": torch.tensor([10.0, 1.0])}, "one bound per state"),
        ({"state_high": torch.tensor([0.0])}, "below its state_high"),
        ({"horizon": 0}, "horizon=0 is invalid"),
        ({"action_values": torch.zeros(3, 2)}, r"must be \(K, 1\)"),
    ]:
        with pytest.raises(ValueError, match=match):
            StepModel(**{**good, **change})
