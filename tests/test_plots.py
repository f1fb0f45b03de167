"""Tests of rl4eng.plots: every plot writes a readable PNG, and the grid world arrows are right."""

from __future__ import annotations

import matplotlib.image as mpimg
import pytest
import torch
from torchrl.envs.utils import step_mdp

from rl4eng import plots
from rl4eng.plants import BatteryEnv, GridWorldEnv, TankLevelEnv, plant_of
from rl4eng.plants.battery.figures import plot_battery_trajectories
from rl4eng.plants.gridworld.figures import gridworld_action_grid, plot_gridworld_policies
from rl4eng.plants.tank.figures import plot_tank_trajectories
from rl4eng.policy import FixedPolicy


def plot_trajectories(env, trajectories, alive, out_dir, *, policies=None):
    """The figure the plant of ``env`` declares (what the evaluation harness writes)."""
    return plant_of(env).plot_trajectories(
        env, trajectories, alive, out_dir, policies=policies or {}
    )


class ConstantAction(FixedPolicy):
    """The same discrete action everywhere."""

    def __init__(self, action: int) -> None:
        super().__init__(["state"])
        self.action = action

    def act(self, tensordict):
        return torch.full_like(tensordict["state"], self.action)


class ConstantInflow(FixedPolicy):
    """The same continuous inflow (m^3/s) everywhere."""

    def __init__(self, inflow: float) -> None:
        super().__init__(["level"])
        self.inflow = inflow

    def act(self, tensordict):
        return torch.full_like(tensordict["level"], self.inflow)


class StateModFour(FixedPolicy):
    """Action ``state % 4``: a different action per cell, to pin down the grid's orientation."""

    def __init__(self) -> None:
        super().__init__(["state"])

    def act(self, tensordict):
        return tensordict["state"] % 4


def rollout(env, act, steps=None):
    """Stacked transitions ``(batch, T)`` and the first-episode mask, as the harness gives them."""
    td = env.reset()
    out = []
    for _ in range(steps or env.max_steps):
        td["action"] = act(td)
        td = env.step(td)
        out.append(td.clone())
        td = step_mdp(td, keep_other=True)
    traj = torch.stack(out, dim=-1)
    done = traj["next", "done"][..., 0]
    # Alive: every step up to and including the first done.
    alive = (done.long().cumsum(-1) - done.long()) == 0
    return traj, alive


def assert_png(path, min_px=300, max_px=4000):
    assert path.exists() and path.stat().st_size > 0
    image = mpimg.imread(path)
    height, width = image.shape[:2]
    assert min_px <= height <= max_px and min_px <= width <= max_px


@pytest.fixture(scope="module")
def tank_data():
    env = TankLevelEnv(batch_size=1).with_batch(4, seed=0)
    trajs, alive = {}, {}
    trajs["pid"], alive["pid"] = rollout(
        env, lambda td: (0.7 + 0.8 * (td["setpoint"] - td["level"])).clamp(0.0, 2.0)
    )
    env.set_seed(0)
    trajs["hold"], alive["hold"] = rollout(env, lambda td: torch.full_like(td["level"], 1.1))
    return env, trajs, alive


@pytest.fixture(scope="module")
def battery_data():
    env = BatteryEnv(batch_size=1).with_batch(4, seed=0)
    trajs, alive = {}, {}
    for name, act in {
        "hold": lambda td: torch.ones_like(td["hour"][..., 0]),
        # cheap at night, dear in the afternoon
        "rule": lambda td: torch.where(
            td["hour"][..., 0] < 6, 0, torch.where(td["hour"][..., 0] >= 14, 2, 1)
        ),
    }.items():
        env.set_seed(0)
        trajs[name], alive[name] = rollout(env, act)
    return env, trajs, alive


def test_tank_trajectories(tank_data, tmp_path):
    env, trajs, alive = tank_data
    assert torch.allclose(trajs["pid"]["level"][:, 0], trajs["hold"]["level"][:, 0])
    path = plot_tank_trajectories(env, trajs, alive, tmp_path / "tank.png", episode=1)
    assert_png(path)


def test_tank_discrete_actions(tmp_path):
    env = TankLevelEnv(action_mode="discrete", max_steps=20).with_batch(2, seed=0)
    traj, alive = rollout(env, lambda td: torch.full_like(td["state"], 2))
    paths = plot_trajectories(env, {"qlearning": traj}, {"qlearning": alive}, tmp_path)
    assert paths == [tmp_path / "trajectories.png"]
    assert_png(paths[0])


def test_battery_trajectories(battery_data, tmp_path):
    env, trajs, alive = battery_data
    path = plot_battery_trajectories(env, trajs, alive, tmp_path / "battery.png")
    assert_png(path)
    assert plot_trajectories(env, trajs, alive, tmp_path) == [tmp_path / "trajectories.png"]


def test_episode_out_of_range(battery_data, tmp_path):
    env, trajs, alive = battery_data
    with pytest.raises(ValueError, match="episode=9"):
        plot_battery_trajectories(env, trajs, alive, tmp_path / "x.png", episode=9)


def test_gridworld_action_grid_constant():
    env = GridWorldEnv()
    for action in range(4):
        grid = gridworld_action_grid(env, ConstantAction(action))
        assert grid.shape == (4, 4)
        assert (grid == action).all()


def test_gridworld_action_grid_orientation():
    env = GridWorldEnv(size=5, goal=(4, 4), pit=(2, 1))
    grid = gridworld_action_grid(env, StateModFour())
    for y in range(5):
        for x in range(5):
            assert grid[y, x] == (y * 5 + x) % 4


def test_gridworld_policies(tmp_path):
    env = GridWorldEnv()
    policies = {"right": ConstantAction(1), "up": ConstantAction(0), "random": ConstantAction(3)}
    path = plot_gridworld_policies(env, policies, tmp_path / "grid.png")
    assert_png(path, min_px=200)
    # up the left wall, then right along the top: the goal after 6 steps
    traj, alive = rollout(
        env.with_batch(2), lambda td: (td["position"][..., 1] >= 3).long(), steps=10
    )
    assert alive.sum(-1).tolist() == [6, 6]
    paths = plot_trajectories(env, {"right": traj}, {"right": alive}, tmp_path, policies=policies)
    assert paths == [tmp_path / "policies.png"]
    assert_png(paths[0], min_px=200)
    # only random policies: the bare grid is still drawn
    assert_png(plot_gridworld_policies(env, {"random": None}, tmp_path / "g2.png"), 200)


def test_learning_curve_in_score_and_gap(tmp_path):
    references = {"pid": -20.0, "pid_tuned": -10.5, "random": -200.0, "optimal": -10.0}
    # From the untrained agent (frame 0, far below the reference) to near the optimum.
    history = [{"frames": 0, "eval_return": -60.0}] + [
        {"frames": f, "eval_return": -10.0 - 10.0 / f} for f in range(1000, 5001, 1000)
    ]
    x, score = plots.scores_of(history, references, "pid")
    assert x.tolist() == [0, 1000, 2000, 3000, 4000, 5000]
    assert score[0] == pytest.approx(-4.0) and score[-1] == pytest.approx(0.9998)
    # a recorded score is used as it is
    assert plots.scores_of([{"frames": 5, "eval_score": 0.5}], {}, "pid")[1].tolist() == [0.5]
    lines = plots.reference_scores(references, "pid")
    assert lines == pytest.approx({"pid": 0.0, "pid_tuned": 0.95, "random": -18.0, "optimal": 1.0})
    assert plots.gap([0.98, 0.997, 1.0, 1.2]).tolist() == pytest.approx(
        [0.02, 0.003, plots.GAP_FLOOR, plots.GAP_FLOOR]
    )
    path = plots.plot_learning_curve(
        history, tmp_path / "lc.png", references=references, reference="pid", name="ppo"
    )
    assert_png(path)
    with pytest.raises(ValueError, match="'optimal'"):
        plots.plot_learning_curve(history, tmp_path / "x.png", references={}, reference="pid")


@pytest.mark.slow
def test_gap_bars(tmp_path):
    table = {
        "tank": {"pid": (0.0, 0.0, 0.0), "ppo": (0.997, 0.996, 0.998), "optimal": (1.0, 1.0, 1.0)},
        "battery": {"hold": (0.0, 0.0, 0.0), "dqn": (1.0, float("nan"), float("nan"))},
    }
    assert_png(plots.plot_gap_bars(table, tmp_path / "gaps.png"))


def test_learning_curves_by_env(tmp_path):
    frames = [0, 1000, 2000, 3000]
    curve = {
        "frames": frames,
        "mean": [-3, 0.5, 0.9, 0.99],
        "lo": [-4, 0.4, 0.85, 0.985],
        "hi": [-2, 0.6, 0.95, 0.995],
    }
    curves = {"tank": {"ppo": curve, "dqn": curve}, "gridworld": {"qlearning": curve}}
    lines = {"tank": {"optimal": 1.0, "pid": 0.0, "random": -9.5}, "gridworld": {"random": 0.0}}
    assert_png(plots.plot_learning_curves_by_env(curves, tmp_path / "curves.png", lines=lines))


def test_agents_have_colours_no_reference_has():
    """An agent's line is never the colour of the tank's setpoint or of a battery action cell."""
    from matplotlib.colors import to_rgb

    from rl4eng.plants.battery.figures import BATTERY_ACTION_COLORS
    from rl4eng.plants.tank.figures import SETPOINT_COLOR

    references = {to_rgb(c) for c in (SETPOINT_COLOR, *BATTERY_ACTION_COLORS)}
    for agent in ("dqn", "ppo", "qlearning", "sb3_ppo", "sb3_dqn"):
        assert to_rgb(plots.policy_style(agent)["color"]) not in references, agent


@pytest.mark.slow
def test_tank_policy_view_matches_the_policies(tmp_path):
    env = TankLevelEnv()
    full, half = ConstantInflow(2.0), ConstantInflow(0.5)
    levels = torch.tensor([1.0, 5.0, 9.0])
    from rl4eng.plants.tank.figures import tank_inflow_map

    assert tank_inflow_map(env, full, levels).tolist() == [2.0, 2.0, 2.0]
    optimum = plant_of(env).optimum(env)
    inflow = tank_inflow_map(env, optimum, levels)
    assert inflow[0] == 2.0 and inflow[2] == 0.0  # fill when low, close when high
    paths = plant_of(env).plot_policy_view(env, {"ppo": half, "optimal": optimum}, tmp_path)
    assert paths == [tmp_path / "policy_view.png"]
    assert_png(paths[0])
    # a setpoint that varies: one map over level and setpoint per policy
    stepped = TankLevelEnv(max_steps=20, setpoint_steps=[[10, 7.0]])
    paths = plant_of(stepped).plot_policy_view(stepped, {"ppo": half, "optimal": None}, tmp_path)
    assert_png(paths[0])


def test_battery_policy_view_matches_the_policies(tmp_path):
    env = BatteryEnv()
    from rl4eng.plants.battery.figures import battery_action_map

    charges = torch.tensor([0.0, 5.0, 10.0])
    actions = battery_action_map(env, StateModFour(), charges)
    assert actions.shape == (3, 24)
    # the policy saw the state of each (charge, hour): hour * bins + charge bin
    expected = (torch.arange(24) * env.n_charge_bins + torch.tensor([[0], [5], [10]])) % 4
    assert torch.equal(actions, expected)
    optimum = plant_of(env).optimum(env)
    paths = plant_of(env).plot_policy_view(
        env, {"dqn": ConstantAction(1), "optimal": optimum}, tmp_path
    )
    assert paths == [tmp_path / "policy_view.png"]
    assert_png(paths[0])


def test_gridworld_policy_view(tmp_path):
    env = GridWorldEnv()
    policies = {"qlearning": ConstantAction(1), "optimal": plant_of(env).optimum(env)}
    paths = plant_of(env).plot_policy_view(env, policies, tmp_path)
    assert paths == [tmp_path / "policy_view.png"]
    assert_png(paths[0], min_px=200)


def test_place_puts_plants_in_a_chosen_state():
    env = TankLevelEnv().with_batch(2)
    td = env.place(level=2.5)
    assert td["level"].flatten().tolist() == [2.5, 2.5] and td["state"].tolist() == [4, 4]
    assert td["observation"][0].tolist() == [2.5, -2.5, 5.0]
    with pytest.raises(ValueError, match=r"level=12.0 is out of range: it must lie in \[0, 10\]"):
        env.place(level=12.0)
    with pytest.raises(ValueError, match="'lvl' is not a state of the tank"):
        env.place(lvl=1.0)
    with pytest.raises(ValueError, match="off the grid"):
        GridWorldEnv().place(position=[4, 0])


def test_policy_style_consistent():
    assert plots.policy_style("pid")["color"] == "tab:blue"
    assert plots.policy_style("optimal") == {"color": "black", "linestyle": "--"}
    first = plots.policy_style("some_new_agent")
    assert plots.policy_style("some_new_agent") == first
    assert plots.policy_style("another_new_agent")["color"] != first["color"]
