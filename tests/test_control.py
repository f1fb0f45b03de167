"""Tests of the generic controllers of rl4eng.control: the DP optimum, PID, tuner and MPC."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.envs.utils import step_mdp

from rl4eng.config import EVAL_SEED
from rl4eng.control.dp import TooManyStatesError, refine_check, shifted, solve, solve_windows
from rl4eng.control.model import StepModel
from rl4eng.control.mpc import MPC
from rl4eng.control.pid import PID, PIDMemory
from rl4eng.control.simc import simc_gains, step_test
from rl4eng.control.tuning import simulate_returns, tune, tune_pid
from rl4eng.errors import ConfigError
from rl4eng.evaluate import evaluate
from rl4eng.plants import TankLevelEnv
from rl4eng.plants.tank.baselines import chapter_pid
from rl4eng.plants.tank.optimal import TankOptimal
from rl4eng.policy import FixedPolicy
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


# ---------------------------------------------------------------------------------- PID
def _pid_steps(pid, measurements, setpoint, steps=None):
    """Outputs of ``pid`` through its tensordict memory for a sequence of (B,) measurements."""
    memory: dict = {}
    outputs = []
    for t, level in enumerate(measurements):
        level = torch.as_tensor(level, dtype=torch.float32).reshape(-1, 1)
        step = torch.full_like(level, t, dtype=torch.int64) if steps is None else steps[t]
        td = TensorDict(
            {"level": level, "setpoint": torch.full_like(level, setpoint), "step_count": step},
            batch_size=[level.shape[0]],
        )
        td.update(memory)
        td = pid(td)
        memory = {key: td.get(key) for key in pid.memory_keys}
        outputs.append(td.get("action").clone())
    return torch.stack(outputs)


def test_pid_filters_the_derivative_with_its_time_constant():
    env = TankLevelEnv()  # dt = 0.5 s, inflow in [0, 2]
    filtered = PID(env, measured="level", kp=1.0, kd=0.5)  # T_f = dt: weight 1/2
    raw = PID(env, measured="level", kp=1.0, kd=0.5, derivative_filter_time=0.0)
    assert filtered.memory_keys == ["pid_integral", "pid_prev_measurement", "pid_derivative"]
    assert raw.memory_keys == ["pid_integral", "pid_prev_measurement"]
    levels = [5.0, 5.5, 5.5]
    # e = 1, 0.5, 0.5; d = 0, -1, 0 m/s; filtered D = 0, -0.5, -0.25.
    got = _pid_steps(filtered, levels, 6.0)[:, 0, 0]
    assert torch.allclose(got, torch.tensor([1.0, 0.5 - 0.25, 0.5 - 0.125]))
    got = _pid_steps(raw, levels, 6.0)[:, 0, 0]
    assert torch.allclose(got, torch.tensor([1.0, 0.0, 0.5]))
    # A filter time of 3 dt weighs the new derivative by 1/4.
    slow = PID(env, measured="level", kp=1.0, kd=0.5, derivative_filter_time=1.5)
    assert slow.filter_weight == pytest.approx(0.25)


def test_pid_clears_its_memory_where_an_episode_starts():
    env = TankLevelEnv(batch_size=2)
    pid = PID(env, measured="level", kp=0.1, ki=0.5)
    steps = [torch.tensor([[0], [0]]), torch.tensor([[1], [0]]), torch.tensor([[2], [1]])]
    out = _pid_steps(pid, [[4.0, 4.0]] * 3, 5.0, steps)[:, :, 0]
    # Plant 1 restarts at step 1: its integral is cleared there, so it lags plant 0 by a step.
    assert out[1, 1] == out[0, 1] == out[0, 0]
    assert out[2, 1] == out[1, 0]
    assert out[2, 0] > out[1, 0] > out[0, 0]


def test_pid_reverse_acting_winds_up_only_off_the_limit():
    """Negative gains (more actuator lowers the measurement): anti-windup reads Ki e's sign."""
    env = TankLevelEnv()
    pid = PID(env, measured="level", kp=-2.0, ki=-1.0, derivative_filter_time=0.0)
    setpoint = torch.tensor([[5.0], [5.0]])
    measurement = torch.tensor([[9.0], [5.2]])  # above the setpoint: e < 0, push = Ki e > 0
    integral = torch.zeros(2, 1)
    output, memory = pid.step_law(measurement, setpoint, None, PIDMemory(integral, measurement))
    assert output[0, 0] == 2.0  # saturated high: the integral is frozen
    assert memory.integral[0, 0] == 0.0
    assert 0.0 < output[1, 0] < 2.0  # inside the limits: it integrates
    assert memory.integral[1, 0] == pytest.approx(-0.2 * 0.5)
    wound = PID(env, measured="level", kp=-2.0, ki=-1.0, anti_windup=False)
    _, memory = wound.step_law(measurement, setpoint, None, PIDMemory(integral, measurement))
    assert memory.integral[0, 0] == pytest.approx(-4.0 * 0.5)


def test_pid_gains_per_plant_are_many_pids_at_once():
    env = TankLevelEnv(batch_size=3)
    gains = torch.tensor([0.1, 0.4, 1.5])
    batched = _pid_steps(
        PID(env, measured="level", kp=gains, ki=0.3 * gains, kd=gains),
        [[2.0, 2.0, 2.0], [2.5, 2.5, 2.5], [3.5, 3.5, 3.5]],
        5.0,
    )
    for i, gain in enumerate(gains.tolist()):
        single = PID(TankLevelEnv(), measured="level", kp=gain, ki=0.3 * gain, kd=gain)
        alone = _pid_steps(single, [[2.0], [2.5], [3.5]], 5.0)
        assert torch.allclose(batched[:, i], alone[:, 0])


def test_pid_reads_an_observation_entry_and_a_fixed_setpoint_and_rounds_discrete_actions():
    env = TankLevelEnv(action_mode="discrete", batch_size=4)
    td = env.reset()
    with pytest.raises(ValueError, match="no action_values: pass action_values="):
        PID(env, measured=("observation", 0), kp=1.0)
    pid = PID(env, measured=("observation", 0), setpoint=5.0, kp=0.3, action_values=env.flow_rates)
    assert pid.low == 0.0 and pid.high == 2.0
    output, _ = pid.step_law(td["observation"][..., :1], 5.0, td["step_count"] == 0)
    expected = (0.3 * (5.0 - td["observation"][..., 0])).clamp(0.0, 2.0)
    assert torch.allclose(output[..., 0], expected)
    index = pid(td)["action"]
    assert index.dtype == torch.int64 and index.shape == (4,)
    assert torch.equal(index, (expected.unsqueeze(-1) - env.flow_rates).abs().argmin(-1))


def test_pid_says_what_is_wrong_with_its_options():
    env = TankLevelEnv()
    with pytest.raises(ValueError, match="measured=3 is invalid"):
        PID(env, measured=3, kp=1.0)
    with pytest.raises(ValueError, match="derivative='setpoint' is invalid"):
        PID(env, measured="level", kp=1.0, derivative="setpoint")
    with pytest.raises(ValueError, match="derivative_filter_time=-1.0 is invalid"):
        PID(env, measured="level", kp=1.0, derivative_filter_time=-1.0)
    pid = PID(env, measured="observation", kp=1.0)
    with pytest.raises(
        ValueError, match=r"holds 3 entries per plant: name one.*\('observation', 0\)"
    ):
        pid(env.reset())


def test_tank_pids_are_generic_pids():
    from rl4eng.plants.tank.baselines import PIDPolicy

    env = TankLevelEnv()
    chapter = chapter_pid(env)
    assert isinstance(chapter, PID)
    assert (chapter.kp, chapter.ki, chapter.kd) == (0.8, 0.1, 0.2)
    assert chapter.derivative == "error" and not chapter.anti_windup and not chapter.filtered
    tuned = PIDPolicy(env, kp=1.0, ki=1.0, kd=0.1, anti_windup=True, derivative_on_measurement=True)
    assert tuned.derivative == "measurement" and tuned.anti_windup and not tuned.filtered


# ---------------------------------------------------------------------------------- tuner
class ConstantInflow(FixedPolicy):
    """A policy of one parameter per plant: a constant inflow (m^3/s)."""

    def __init__(self, env, inflow: torch.Tensor) -> None:
        super().__init__(in_keys=["level"])
        self.inflow = inflow.to(torch.float32).reshape(-1, 1)

    def act(self, tensordict):
        return self.inflow.clone()


@pytest.mark.slow
def test_tune_finds_the_best_constant_inflow_of_a_brute_force_grid():
    env = TankLevelEnv(max_steps=20)
    space = {"inflow": (0.0, 2.0)}
    result = tune(ConstantInflow, space, env, budget=300, seed=3, n_starts=8)
    assert result.evaluations == 300 and result.n_starts == 8
    grid = torch.linspace(0.0, 2.0, 401, dtype=torch.float64).unsqueeze(-1)
    draws = derive_seed(3, "tune draws")
    brute = simulate_returns(env, ConstantInflow, grid, n_starts=8, draw_seed=draws)
    assert result.train_return >= float(brute.max()) - 1e-4
    again = simulate_returns(
        env, ConstantInflow, torch.tensor([[result.inflow]]), n_starts=8, draw_seed=draws
    )
    assert float(again[0]) == pytest.approx(result.train_return, abs=1e-9)
    assert tune(ConstantInflow, space, env, budget=300, seed=3, n_starts=8) == result


def test_tune_is_deterministic_and_spends_its_budget():
    env = TankLevelEnv(max_steps=5)
    first = tune(ConstantInflow, {"inflow": (0.0, 2.0)}, env, budget=40, seed=1, n_starts=4)
    assert first.evaluations == 30  # two generations of 15: the budget rounded down
    assert 0.0 <= first.inflow <= 2.0 and first.params == {"inflow": first.inflow}
    assert tune(ConstantInflow, {"inflow": (0.0, 2.0)}, env, budget=40, seed=1, n_starts=4) == first
    other = tune(ConstantInflow, {"inflow": (0.0, 2.0)}, env, budget=40, seed=2, n_starts=4)
    assert other.inflow != first.inflow


def test_tune_draws_training_plants_not_the_evaluation_starts():
    env = TankLevelEnv()
    tuning_starts = env.with_batch(32, seed=derive_seed(12345, "tune draws")).reset()["level"]
    assert not torch.isin(tuning_starts, eval_starts(env)["level"]).any()


def test_tune_checks_its_space_and_budget():
    env = TankLevelEnv(max_steps=5)
    with pytest.raises(ConfigError, match="budget=10 is too small.*budget >= 30"):
        tune(ConstantInflow, {"inflow": (0.0, 2.0)}, env, budget=10)
    with pytest.raises(ConfigError, match=r"inflow=\(0.0, 2.0, 'log'\) is invalid"):
        tune(ConstantInflow, {"inflow": (0.0, 2.0, "log")}, env)
    with pytest.raises(ConfigError, match="space is empty"):
        tune(ConstantInflow, {}, env)
    with pytest.raises(ConfigError, match=r"tunes kp, ki and kd.*\['inflow'\]"):
        tune_pid(env, measured="level", space={"inflow": (0.0, 1.0)})


@pytest.mark.slow
def test_tune_pid_is_at_least_as_good_as_the_tank_tuner_on_its_training_draws():
    """Same PID structure, same 32 training starts, about the same budget (1980 vs 2049)."""
    from rl4eng.plants.tank.tuning import pid_returns, training_draws
    from rl4eng.plants.tank.tuning import tune_pid as tank_tune_pid

    env = TankLevelEnv()
    tank = tank_tune_pid(env, seed=12345)
    generic = tune_pid(
        env,
        measured=("observation", 0),
        seed=12345,
        draw_seed=12345,  # the tank tuner's training starts
        n_starts=32,
        derivative_filter_time=0.0,  # the tank's tuned PID: unfiltered, anti-windup, on y
    )
    assert generic.evaluations <= tank.n_candidates
    draws = training_draws(env, 32, 12345)

    def train_return(t) -> float:
        gains = [torch.tensor([g], dtype=torch.float32) for g in (t.kp, t.ki, t.kd)]
        return float(pid_returns(env, draws.starts, *gains, draws=draws).mean())

    assert train_return(generic) == pytest.approx(generic.train_return, abs=1e-6)
    assert train_return(generic) >= train_return(tank)


# ---------------------------------------------------------------------------------- MPC
def _tank_policies_act(env, policies, steps):
    """The actions of each policy along the first policy's trajectory (equal policies: same)."""
    td = env.reset()
    actions = {name: [] for name in policies}
    lead = next(iter(policies.values()))
    for _ in range(steps):
        for name, policy in policies.items():
            actions[name].append(policy.act(td.clone()))
        td = env.step(lead(td))
        td = step_mdp(td, keep_other=True)
    return {name: torch.stack(a) for name, a in actions.items()}


@pytest.mark.parametrize("setpoint_steps", [[], [[6, 7.0]]])
def test_mpc_over_the_whole_episode_is_the_dp_optimum(setpoint_steps):
    """A window reaching the end is the DP's tail: solved once (time-invariant) or per step."""
    env = TankLevelEnv(max_steps=12, batch_size=16, setpoint_steps=setpoint_steps)
    model = tank_model(env)
    options = {"points": 51, "action_points": 11}
    optimum = solve(model, **options).policy(env)
    mpc = MPC(model, env, horizon=50, **options)
    acts = _tank_policies_act(env, {"optimal": optimum, "mpc": mpc}, 12)
    assert torch.equal(acts["mpc"], acts["optimal"])
    assert list(mpc.solutions) == ([-1] if not setpoint_steps else list(range(12)))


def test_every_window_solved_in_one_pass_is_each_window_solved_alone():
    """solve_windows shares each step's transitions between the windows: the same tables."""
    env = TankLevelEnv(max_steps=10, setpoint_steps=[[4, 7.0]])
    model = tank_model(env)
    options = {"points": 41, "action_points": 9}
    windows = solve_windows(model, 3, **options)
    assert list(windows) == list(range(10))
    for start, solution in windows.items():
        alone = solve(shifted(model, start, min(3, 10 - start)), **options)
        assert solution.horizon == alone.horizon
        assert torch.equal(solution.values, alone.values)
    # The MPC of a time-varying model solves them all when it first acts, then reads them.
    mpc = MPC(model, env, horizon=3, **options)
    mpc.act(env.reset())
    assert list(mpc.solutions) == list(range(10))
    assert all(torch.equal(mpc.solutions[s].values, windows[s].values) for s in windows)
    with pytest.raises(ValueError, match="length=0 is invalid"):
        solve_windows(model, 0, **options)


def test_mpc_with_a_short_horizon_is_between_the_pid_and_the_optimum():
    env = TankLevelEnv(max_steps=30)
    model = tank_model(env)
    options = {"points": 101, "action_points": 21}
    policies = {
        "optimal": solve(model, **options).policy(env),
        "mpc": MPC(model, env, horizon=3, **options),
        "pid": chapter_pid(env),
    }
    result = evaluate(policies, env, episodes=16).summary()
    returns = {name: entry["return_mean"] for name, entry in result.items()}
    # Not above the optimum beyond the grid DP's own accuracy (the grid optimum is within ~1e-4).
    assert returns["pid"] < returns["mpc"] <= returns["optimal"] + 1e-4 * abs(returns["optimal"])
    assert list(policies["mpc"].solutions) == [-1]  # one 3-step solve serves every step


def _three_tanks(steps: int) -> tuple[StepModel, StepModel]:
    """Three independent continuous tanks as one 3-D model (too large for the grid DP)."""
    single = tank_model(TankLevelEnv(max_steps=steps))

    def step(state, action, t):
        parts = [single.step(state[:, i : i + 1], action[:, i : i + 1], t) for i in range(3)]
        return torch.cat([p[0] for p in parts], dim=-1), sum(p[1] for p in parts)

    triple = StepModel(
        state_names=("level_1", "level_2", "level_3"),
        state_low=torch.zeros(3),
        state_high=torch.full((3,), 10.0),
        action_low=torch.zeros(3),
        action_high=torch.full((3,), 2.0),
        horizon=steps,
        step=step,
        time_invariant=True,
    )
    return single, triple


class _ThreeTankEnv:
    """What the MPC reads of an env: its action spec (three inflows)."""

    action_spec = Bounded(0.0, 2.0, (1, 3))


def _cem_returns(mpc, triple, starts, steps):
    state, total = starts.clone(), torch.zeros(starts.shape[0], dtype=torch.float64)
    for t in range(steps):
        step = torch.full((starts.shape[0],), t)
        td = TensorDict(
            {**{n: state[:, i : i + 1] for i, n in enumerate(triple.state_names)}},
            batch_size=[starts.shape[0]],
        )
        td["step_count"] = step.unsqueeze(-1)
        action = mpc.act(td)
        assert action.shape == (starts.shape[0], 3)
        state, reward = triple.step(state, action.double(), step)
        total += reward
    return total


def test_mpc_of_a_large_state_plans_with_torchrl_cem_reproducibly():
    single, triple = _three_tanks(6)
    with pytest.raises(ValueError, match="at most 2 dimensions, this one has 3: use planner='cem'"):
        MPC(triple, _ThreeTankEnv(), planner="dp")
    mpc = MPC(triple, _ThreeTankEnv(), horizon=3, num_candidates=32, optim_steps=2, top_k=4)
    assert mpc.planner == "cem"
    starts = torch.tensor([[2.0, 5.0, 8.0], [9.0, 1.0, 4.0]], dtype=torch.float64)
    first = _cem_returns(mpc, triple, starts, 6)
    mpc.reset_seed()
    assert torch.equal(_cem_returns(mpc, triple, starts, 6), first)


@pytest.mark.slow
def test_mpc_cem_comes_close_to_the_optimum_of_three_tanks():
    """Three independent tanks: the optimum is three 1-D DPs; the CEM MPC is within 5 % of it."""
    single, triple = _three_tanks(20)
    generator = torch.Generator().manual_seed(0)
    starts = torch.tensor([[2.0, 5.0, 8.0]]) + torch.rand(8, 3, generator=generator)
    starts = starts.double()
    optimum = solve(single, 201, action_points=21)
    best = sum(optimum.mean_return(starts[:, i : i + 1]) for i in range(3))
    mpc = MPC(triple, _ThreeTankEnv(), horizon=5)
    achieved = float(_cem_returns(mpc, triple, starts, 20).mean())
    constant = torch.zeros(8, dtype=torch.float64)
    state = starts.clone()
    for t in range(20):  # the steady-state inflow at the setpoint, held: far from optimal
        state, reward = triple.step(state, torch.full((8, 3), 0.5 * 5**0.5), torch.full((8,), t))
        constant += reward
    assert achieved <= best + 1e-4 * abs(best)
    assert best - achieved <= 0.05 * abs(best)
    assert achieved > float(constant.mean()) / 3


def test_mpc_checks_its_options():
    env = TankLevelEnv()
    model = tank_model(env)
    with pytest.raises(ValueError, match="horizon=0 is invalid"):
        MPC(model, env, horizon=0)
    with pytest.raises(ValueError, match="planner='ilqr' is invalid"):
        MPC(model, env, planner="ilqr")
    with pytest.raises(ValueError, match="env's action spec is discrete"):
        MPC(model, TankLevelEnv(action_mode="discrete"))


# ---------------------------------------------------------------------------------- SIMC
def _first_order(gain: float, tau: float, dt: float, *, delay: bool = False) -> StepModel:
    """``tau dy/dt = gain u - y`` by explicit Euler, with (``delay``) one step of input delay."""

    def step(state, action, t):
        drive = state[:, 1:] if delay else action
        level = state[:, :1] + dt / tau * (gain * drive - state[:, :1])
        if delay:
            return torch.cat([level, action], dim=-1), -(level[:, 0] ** 2)
        return level, -(level[:, 0] ** 2)

    n = 2 if delay else 1
    return StepModel(
        state_names=("y", "u_delayed")[:n],
        state_low=torch.full((n,), -100.0),
        state_high=torch.full((n,), 100.0),
        action_low=torch.tensor([-1.0]),
        action_high=torch.tensor([1.0]),
        horizon=100,
        step=step,
        time_invariant=True,
    )


def test_step_test_fits_a_first_order_plant():
    test = step_test(_first_order(3.0, 20.0, 0.5), measured="y", setpoint=0.6, dt=0.5)
    assert not test.integrating
    assert test.gain == pytest.approx(3.0, rel=1e-4)  # 400 steps: settled to e^-10
    assert test.operating_action == pytest.approx(0.2, abs=1e-3)
    assert test.time_constant == pytest.approx(20.0, rel=0.03)
    assert test.dead_time < 0.5
    gains = simc_gains(_first_order(3.0, 20.0, 0.5), measured="y", setpoint=0.6, dt=0.5)
    theta = test.dead_time + 0.25
    assert gains.kp == pytest.approx(test.time_constant / (test.gain * 2 * theta), rel=1e-9)
    assert gains.ki == pytest.approx(gains.kp / (8 * theta), rel=1e-9)
    assert gains.kd == 0.0


def test_step_test_sees_dead_time_sign_and_integration():
    delayed = step_test(
        _first_order(3.0, 20.0, 0.5, delay=True), measured="y", setpoint=0.6, dt=0.5
    )
    assert delayed.dead_time == pytest.approx(0.5, abs=0.25)
    reverse = simc_gains(_first_order(-2.0, 10.0, 0.5), measured="y", setpoint=-1.0, dt=0.5)
    assert reverse.test.gain == pytest.approx(-2.0, rel=1e-6)
    assert reverse.kp < 0 and reverse.ki < 0

    def integrator(state, action, t):
        level = (state + 0.5 * 0.3 * (action - 0.1)).clamp(-100.0, 100.0)
        return level, -(level[:, 0] ** 2)

    model = dataclasses.replace(_first_order(1.0, 1.0, 0.5), step=integrator, horizon=25)
    test = step_test(model, measured="y", setpoint=0.0, dt=0.5)
    assert test.integrating and test.gain == pytest.approx(0.3, rel=1e-6)
    with pytest.raises(ValueError, match="measured='level' is not a state of the model"):
        step_test(model, measured="level", setpoint=0.0, dt=0.5)
    stuck = dataclasses.replace(model, step=lambda s, a, t: (s, -(s[:, 0] ** 2)))
    with pytest.raises(ValueError, match="does not move the measurement there; give pid gains"):
        step_test(stuck, measured="y", setpoint=0.0, dt=0.5)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["continuous", "discrete"])
def test_simc_pi_of_the_tank_beats_the_chapter_pid(mode):
    env = TankLevelEnv(action_mode=mode)
    gains = simc_gains(tank_model(env), measured="level", setpoint=5.0, dt=env.dt)
    values = {"action_values": env.flow_rates} if mode == "discrete" else {}
    simc = PID(env, measured="level", kp=gains.kp, ki=gains.ki, kd=gains.kd, **values)
    result = evaluate({"simc": simc, "pid": chapter_pid(env)}, env, episodes=32).summary()
    assert result["simc"]["return_mean"] > 0.5 * result["pid"]["return_mean"]
