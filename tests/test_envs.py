"""Tests of the plants' envs: specs, seeding, partial reset, batching, the chapter's plants, bad input.

The chapter's own classes (verbatim, in :mod:`rl4eng.chapter`) serve as numpy oracles: our batched TorchRL plants, forced to the same start state and driven by
the same actions, must reproduce their states and rewards (to 1e-5; the chapter simulates in
float64, we in float32).
"""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch
from helpers import drive
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs, step_mdp

from rl4eng.chapter import (
    GYM_AVAILABLE,
    ChapterBatteryEnv,
    ChapterTankLevelEnv,
    SimpleGridWorld,
    TankLevelGymEnv,
)
from rl4eng.plants import (
    PLANTS,
    BatteryEnv,
    BatteryMarketEnv,
    GridWorldEnv,
    TankLevelEnv,
    make_env,
)
from rl4eng.plants.battery.env import chapter_prices

ATOL = RTOL = 1e-5


# ------------------------------------------------------------------ helpers
#: every registered env, plus the tank in its discrete mode (the one DQN and Q-learning use).
CASES = [(name, {}) for name in PLANTS] + [("tank", {"action_mode": "discrete"})]
CASE_IDS = [name + ("_discrete" if params else "") for name, params in CASES]
#: the physical state each plant keeps (and the key it writes it under).
PHYSICAL = {
    "tank": "level",
    "tank_varying": "level",
    "battery": "charge",
    "battery_market": "charge",
    "gridworld": "position",
}
#: the varying tank without its noise: a batch-1 env draws other noise than a batch's plant i.
NOISE_FREE = {"measurement_noise_std_range": None, "inflow_disturbance_std_range": None}


#: one torch thread per module (tests/conftest.py): the cores are shared.
pytestmark = pytest.mark.usefixtures("one_thread")


def random_actions(env, steps: int, seed: int) -> torch.Tensor:
    """``steps`` random in-range actions for every plant of ``env``, from their own generator."""
    g = torch.Generator().manual_seed(seed)
    if env.discrete_actions:
        return torch.randint(0, env.n_actions, (steps, *env.batch_size), generator=g)
    return env.max_inflow * torch.rand((steps, *env.batch_size, 1), generator=g)


def force_start(env, values, plant: dict | None = None, episode_start=None) -> TensorDict:
    """Reset ``env`` and put each plant at ``values`` (level in m, charge in kWh); return the td.

    ``plant``: further plant-state tensors to set (a varying tank's drawn quantities).
    ``episode_start``: the market battery's week (its first hour's index in the price series).
    """
    td = env.reset()
    values = torch.as_tensor(values, dtype=torch.float32).reshape(env.batch_size)
    for name, value in (plant or {}).items():
        setattr(env, name, value.clone())
    if isinstance(env, TankLevelEnv):
        env.level = values.clone()
        env.measured_level = values.clone()
        if env.history_length:
            env.measurement_history = values.unsqueeze(-1).expand_as(env.inflow_history).clone()
    elif isinstance(env, (BatteryEnv, BatteryMarketEnv)):
        env.charge = values.clone()
    if episode_start is not None:
        env.start = torch.as_tensor(episode_start).reshape(env.batch_size).clone()
    td.update(env._observe())
    return td


def assert_tds_equal(a: TensorDict, b: TensorDict) -> None:
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert torch.equal(a[key], b[key]), key


# ------------------------------------------------------------------ specs
@pytest.mark.parametrize("batch_size", [1, 64, (4, 3), (40, 30)], ids=str)
@pytest.mark.parametrize(("name", "params"), CASES, ids=CASE_IDS)
def test_check_env_specs(name, params, batch_size):
    # (40, 30) = 1200 plants also takes the large-batch code paths (battery observation table,
    # tank column copy, grid world step tables) at a 2-D batch shape.
    env = make_env(name, batch_size=batch_size, seed=0, **params)
    check_env_specs(env, seed=None)
    td = env.reset()
    expected = torch.Size([batch_size] if isinstance(batch_size, int) else batch_size)
    assert td.batch_size == expected
    assert td["step_count"].shape == (*expected, 1)
    assert env.rollout(3, break_when_any_done=False)["next", "reward"].shape == (*expected, 3, 1)


# ------------------------------------------------------------------ determinism
@pytest.mark.parametrize(
    ("name", "params"),
    [*CASES, ("tank", {"measurement_noise_std": 0.2, "inflow_disturbance_std": 0.1})],
    ids=[*CASE_IDS, "tank_noisy"],
)
def test_same_seed_gives_bit_identical_rollouts(name, params):
    runs = []
    for _ in range(2):
        env = make_env(name, batch_size=8, seed=123, **params)
        actions = random_actions(env, 30, seed=7)
        # two episodes: the second reset must draw the same starts again
        runs.append(torch.cat([drive(env, actions), drive(env, actions)], dim=0))
    assert_tds_equal(runs[0], runs[1])


@pytest.mark.parametrize(
    ("name", "params"),
    [
        ("tank", {}),
        ("battery", {}),
        ("tank", {"action_mode": "discrete"}),
        ("tank", {"measurement_noise_std": 0.2, "init_level_low": 5.0, "init_level_high": 5.0}),
    ],
    ids=["tank", "battery", "tank_discrete", "tank_noise_only"],
)
def test_different_seeds_give_different_rollouts(name, params):
    # (The grid world is deterministic: it always starts at (0, 0) and has no noise.)
    env_a = make_env(name, batch_size=8, seed=1, **params)
    env_b = make_env(name, batch_size=8, seed=2, **params)
    actions = random_actions(env_a, 20, seed=7)
    a, b = drive(env_a, actions), drive(env_b, actions)
    key = "observation"
    assert not torch.equal(a[key], b[key])
    if name == "tank" and "measurement_noise_std" in params:
        assert torch.equal(a["level"][0], b["level"][0])  # same start, only the noise differs


def test_gridworld_ignores_the_seed():
    a = drive(GridWorldEnv(batch_size=4, seed=1), random_actions(GridWorldEnv(batch_size=4), 20, 3))
    b = drive(GridWorldEnv(batch_size=4, seed=2), random_actions(GridWorldEnv(batch_size=4), 20, 3))
    assert_tds_equal(a, b)


# ------------------------------------------------------------------ partial reset
@pytest.mark.parametrize("batch_size", [(6,), (2, 3)], ids=str)
@pytest.mark.parametrize(("name", "params"), CASES, ids=CASE_IDS)
def test_partial_reset_redraws_only_the_masked_plants(name, params, batch_size):
    env = make_env(name, batch_size=batch_size, seed=0, **params)
    td = env.reset()
    for action in random_actions(env, 3, seed=1):
        td["action"] = action
        td = step_mdp(env.step(td))
    key = PHYSICAL[name]
    before = td[key].clone()
    mask = torch.zeros((*env.batch_size, 1), dtype=torch.bool)
    mask.view(-1)[::2] = True  # plants 0, 2, 4
    td["_reset"] = mask
    out = env.reset(td.clone())
    m = mask.squeeze(-1)

    # step_count: 0 where masked, untouched elsewhere (in the env and in what reset returns)
    assert env.step_count[m].eq(0).all() and env.step_count[~m].eq(3).all()
    assert out["step_count"][m].eq(0).all() and out["step_count"][~m].eq(3).all()
    # the plants that were not reset keep their state and their observation
    assert torch.equal(out[key][~m], before[~m])
    assert torch.equal(out["observation"][~m], td["observation"][~m])
    # the masked ones start a fresh episode
    assert not out["done"].any()
    if name == "gridworld":
        assert out[key][m].eq(torch.tensor(env.start)).all()
        assert not before[m].eq(torch.tensor(env.start)).all(-1).all()  # they had moved
    elif name in ("tank", "tank_varying"):
        assert not torch.equal(out[key][m], before[m])
        assert (
            out[key][m].ge(env.init_level_low).all() and out[key][m].le(env.init_level_high).all()
        )
    else:
        assert not torch.equal(out[key][m], before[m])
        soc = out[key][m] / env.capacity
        assert soc.ge(env.init_soc_low).all() and soc.le(env.init_soc_high).all()
        hour = out["hour" if name == "battery" else "step_count"]
        assert hour[m].eq(0).all() and hour[~m].eq(3).all()
    # the env's internal state is what it reported
    assert torch.equal(env._observe()[key], out[key])


# ------------------------------------------------------------------ batch equivalence
@pytest.mark.parametrize("batch", [5, 1100])
@pytest.mark.parametrize(("name", "params"), CASES, ids=CASE_IDS)
def test_plant_of_a_batch_follows_the_batch_one_trajectory(name, params, batch):
    # 1100 plants take the large-batch code paths (battery observation table >= 256 plants,
    # tank column copy >= 1024 entries); the batch-1 env takes the small ones.
    if name == "tank_varying":
        params = {**params, **NOISE_FREE}
    env = make_env(name, batch_size=batch, seed=4, **params)
    steps = env.max_steps if name != "gridworld" else 30
    actions = random_actions(env, steps, seed=9)
    td = env.reset()
    starts = td[PHYSICAL[name]].clone()
    drawn = [k for k in getattr(env, "plant_state_keys", ()) if k.startswith("drawn_")]
    plants = {k: getattr(env, k).clone() for k in drawn}
    big = drive(env, actions, td)
    for i in (0, batch // 2, batch - 1):
        one = make_env(name, batch_size=1, seed=999, **params)
        plant = {k: v[i : i + 1] for k, v in plants.items()}
        week = td["episode_start"][i : i + 1] if "episode_start" in td else None
        td1 = (
            force_start(one, starts[i : i + 1], plant, week) if name != "gridworld" else one.reset()
        )
        small = drive(one, actions[:, i : i + 1], td1)
        for key in big.keys(True, True):
            a, b = big[key][:, i], small[key][:, 0]
            if key in ("observation", ("next", "observation")):
                # hour features (sin, cos) may come from a vectorised or a scalar kernel
                torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)
            else:
                assert torch.equal(a, b), (key, i)


def test_gridworld_unchecked_actions_take_the_same_steps():
    # check_actions=False takes the plain (untabulated) computation: same trajectories.
    checked, unchecked = (
        GridWorldEnv(batch_size=16),
        GridWorldEnv(batch_size=16, check_actions=False),
    )
    actions = random_actions(checked, 40, seed=2)
    assert_tds_equal(drive(checked, actions), drive(unchecked, actions))


# ------------------------------------------------------------------ the chapter's plants
def _chapter_tank_run(start: float, flows) -> dict[str, list]:
    chapter = ChapterTankLevelEnv()
    chapter.reset()
    chapter.level = start
    out = {"level": [], "reward": [], "state": [], "done": []}
    for action in flows:
        state, reward, done = chapter.step(int(action))
        out["level"].append(chapter.get_continuous_level())
        out["reward"].append(reward)
        out["state"].append(state)
        out["done"].append(done)
    return out


TANK_STARTS = [1.0, 2.0, 4.5, 7.3, 9.0]


def test_tank_discrete_matches_the_chapter_tabular_class():
    env = TankLevelEnv(action_mode="discrete", batch_size=len(TANK_STARTS))
    actions = random_actions(env, 100, seed=11)
    ours = drive(env, actions, force_start(env, TANK_STARTS))
    for i, start in enumerate(TANK_STARTS):
        ref = _chapter_tank_run(start, actions[:, i])
        # where the chapter stays below the rim, our 10 m clip does not bind
        assert max(ref["level"]) < 10.0
        np.testing.assert_allclose(
            ours["next", "level"][:, i, 0], ref["level"], rtol=RTOL, atol=ATOL
        )
        np.testing.assert_allclose(
            ours["next", "reward"][:, i, 0], ref["reward"], rtol=RTOL, atol=ATOL
        )
        assert ours["next", "state"][:, i].tolist() == ref["state"]
        assert ours["next", "done"][:, i, 0].tolist() == ref["done"]
    assert ours["next", "truncated"][-1].all() and not ours["next", "terminated"].any()


def test_tank_draining_to_empty_matches_the_chapter():
    # From 1 m with the inlet shut, the level reaches 0 and both clip it there.
    ref = _chapter_tank_run(1.0, [0] * 100)
    assert min(ref["level"]) == 0.0
    env = TankLevelEnv(action_mode="discrete")
    ours = drive(env, torch.zeros((100, 1), dtype=torch.int64), force_start(env, [1.0]))
    np.testing.assert_allclose(ours["next", "level"][:, 0, 0], ref["level"], rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(ours["next", "reward"][:, 0, 0], ref["reward"], rtol=RTOL, atol=ATOL)


def test_tank_level_clip_at_the_rim_is_where_we_differ_from_the_chapter():
    # Full inflow from 9 m: the chapter's tabular tank rises past its 10 m rim towards the
    # steady state (2 / 0.5)^2 = 16 m; ours overflows at level_max = 10 m (see envs/tank.py).
    flows = [4] * 100  # index 4 = 2.0 m^3/s
    ref = _chapter_tank_run(9.0, flows)
    env = TankLevelEnv(action_mode="discrete")
    ours = drive(env, torch.full((100, 1), 4), force_start(env, [9.0]))
    level = ours["next", "level"][:, 0, 0].double().numpy()
    reward = ours["next", "reward"][:, 0, 0].double().numpy()
    ref_level = np.asarray(ref["level"])
    crossed = int(np.argmax(ref_level > 10.0))
    assert crossed > 0 and ref_level[-1] > 15.0
    # identical up to the step that crosses the rim ...
    np.testing.assert_allclose(level[:crossed], ref_level[:crossed], rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(reward[:crossed], ref["reward"][:crossed], rtol=RTOL, atol=ATOL)
    # ... then ours stays at the rim, with the reward of a full tank
    assert (level[crossed:] == 10.0).all()
    np.testing.assert_allclose(reward[crossed:], -(25.0 + 0.01 * 4.0), rtol=RTOL, atol=ATOL)
    assert (np.asarray(ref["reward"])[crossed:] < reward[crossed:]).all()


@pytest.mark.skipif(not GYM_AVAILABLE, reason="the chapter's Gymnasium tank needs gymnasium")
@pytest.mark.filterwarnings("ignore:.*precision lowered by casting")  # the chapter's Box bounds
def test_tank_continuous_matches_the_chapter_gymnasium_class():
    # The chapter's Gymnasium tank clips the level at [0, 10] like ours, so even the starts and
    # inflows that fill the tank to the rim agree.
    starts = [*TANK_STARTS, 9.0]
    env = TankLevelEnv(batch_size=len(starts))
    actions = random_actions(env, 100, seed=12)
    actions[:, -1] = 2.0  # the last plant fills up to the rim
    ours = drive(env, actions, force_start(env, starts))
    assert ours["next", "level"][:, -1].max() == 10.0
    for i, start in enumerate(starts):
        chapter = TankLevelGymEnv()
        chapter.reset(seed=0)
        chapter.level = start
        obs, rewards, truncs = [], [], []
        for action in actions[:, i].numpy():
            o, r, terminated, truncated, _ = chapter.step(action)
            obs.append(o)
            rewards.append(r)
            truncs.append(truncated)
            assert not terminated
        np.testing.assert_allclose(
            ours["next", "observation"][:, i], np.stack(obs), rtol=RTOL, atol=ATOL
        )
        np.testing.assert_allclose(ours["next", "reward"][:, i, 0], rewards, rtol=RTOL, atol=ATOL)
        assert ours["next", "truncated"][:, i, 0].tolist() == truncs


def test_battery_matches_the_chapter_class():
    starts = [2.0, 3.3, 5.0, 6.1, 8.0]
    env = BatteryEnv(batch_size=len(starts))
    actions = random_actions(env, 24, seed=13)
    ours = drive(env, actions, force_start(env, starts))
    np.testing.assert_allclose(env.prices, ChapterBatteryEnv().prices, rtol=RTOL, atol=ATOL)
    for i, start in enumerate(starts):
        chapter = ChapterBatteryEnv()
        chapter.reset()
        chapter.battery = start
        for t, action in enumerate(actions[:, i].tolist()):
            (hour, charge_bin), reward, done = chapter.step(action)
            assert ours["next", "charge"][t, i, 0].item() == pytest.approx(
                chapter.battery, abs=ATOL
            )
            assert ours["next", "reward"][t, i, 0].item() == pytest.approx(reward, abs=ATOL)
            assert (
                ours["next", "state"][t, i].item() == hour * chapter.n_battery_states + charge_bin
            )
            assert ours["next", "hour"][t, i, 0].item() == hour
            assert ours["next", "done"][t, i, 0].item() == done


def test_gridworld_matches_the_chapter_class():
    walks = 40
    actions = torch.as_tensor(np.random.default_rng(0).integers(0, 4, size=(100, walks)))
    ours = drive(GridWorldEnv(batch_size=walks), actions)  # steps on after done: cut below
    ended = 0
    for i in range(walks):
        chapter = SimpleGridWorld()
        chapter.reset()
        for t, action in enumerate(actions[:, i].tolist()):
            position, reward, done = chapter.step(action)
            assert tuple(ours["next", "position"][t, i].tolist()) == position
            assert ours["next", "reward"][t, i, 0].item() == pytest.approx(reward, abs=ATOL)
            assert ours["next", "terminated"][t, i, 0].item() == done
            if done:
                ended += 1
                break
    assert ended >= 30  # most random walks end at the goal or the pit within 100 steps


def test_chapter_prices_are_the_chapter_profile():
    np.testing.assert_allclose(chapter_prices(), ChapterBatteryEnv().prices, rtol=1e-12)


# ------------------------------------------------------------------ episode lengths
def test_tank_episode_is_100_steps_then_truncated():
    env = TankLevelEnv(batch_size=3)
    out = drive(env, torch.ones((100, 3, 1)))
    done = out["next", "done"][..., 0]
    assert not done[:-1].any() and done[-1].all()
    assert out["next", "truncated"][-1].all() and not out["next", "terminated"].any()
    assert env.rollout(1000, break_when_any_done=True).shape == (3, 100)


def test_battery_day_is_24_steps_and_its_end_is_terminal():
    env = BatteryEnv(batch_size=3)
    out = drive(env, torch.ones((24, 3), dtype=torch.int64))
    terminated = out["next", "terminated"][..., 0]
    assert not terminated[:-1].any() and terminated[-1].all()
    assert not out["next", "truncated"].any()
    assert out["next", "hour"][-1].eq(24).all()
    assert env.rollout(1000, break_when_any_done=True).shape == (3, 24)


def _gridworld_episode(actions, **params):
    env = GridWorldEnv(**params)
    return drive(env, torch.as_tensor(actions).reshape(-1, 1))


def test_gridworld_truncated_at_max_steps():
    out = _gridworld_episode([3] * 100)  # left, into the wall, forever
    assert out["next", "position"].eq(0).all()
    assert not out["next", "done"][:-1].any()
    assert out["next", "truncated"][-1].all() and not out["next", "terminated"].any()
    short = _gridworld_episode([3] * 7, max_steps=7)
    assert short["next", "truncated"][-1].all() and not short["next", "done"][:-1].any()


def test_gridworld_goal_and_pit_terminate():
    goal = _gridworld_episode([0, 0, 0, 1, 1, 1])  # up x3, right x3: the 6-step optimal path
    assert goal["next", "terminated"][-1].all() and not goal["next", "done"][:-1].any()
    assert goal["next", "position"][-1].tolist() == [[3, 3]]
    assert goal["next", "reward"].sum().item() == pytest.approx(9.5)
    pit = _gridworld_episode([1, 0])  # right, up: into the pit at (1, 1)
    assert pit["next", "terminated"][-1].all() and not pit["next", "truncated"].any()
    assert pit["next", "reward"][-1].item() == -10.0


# ------------------------------------------------------------------ bad parameters
@pytest.mark.parametrize(
    ("cls", "params", "named"),
    [
        (BatteryEnv, {"capacity": 0.0}, "capacity"),
        (BatteryEnv, {"capacity": -1.0}, "capacity"),
        (TankLevelEnv, {"area": 0.0}, "area"),
        (TankLevelEnv, {"area": -2.0}, "area"),
        (TankLevelEnv, {"dt": 0.0}, "dt"),
        (TankLevelEnv, {"dt": -0.5}, "dt"),
        (TankLevelEnv, {"max_steps": 0}, "max_steps"),
        (GridWorldEnv, {"max_steps": 0}, "max_steps"),
        (GridWorldEnv, {"max_steps": -5}, "max_steps"),
        (BatteryEnv, {"hours": 0}, "hours"),
        (BatteryEnv, {"efficiency": 0.0}, "efficiency"),
        (BatteryEnv, {"efficiency": -0.5}, "efficiency"),
        (BatteryEnv, {"efficiency": 1.1}, "efficiency"),
        (TankLevelEnv, {"setpoint": 0.0}, "setpoint"),
        (TankLevelEnv, {"setpoint": -1.0}, "setpoint"),
        (TankLevelEnv, {"setpoint": 10.5}, "setpoint"),
        (TankLevelEnv, {"setpoint": 3.0, "level_max": 2.0}, "setpoint"),
        (TankLevelEnv, {"flow_rates": []}, "flow_rates"),
        (BatteryEnv, {"prices": [0.1] * 23}, "prices"),
        (BatteryEnv, {"prices": [0.1] * 25}, "prices"),
        (BatteryEnv, {"hours": 3, "prices": [0.1] * 24}, "prices"),
    ],
    ids=lambda v: v.__name__ if isinstance(v, type) else str(v),
)
def test_bad_parameter_raises_naming_it(cls, params, named):
    with pytest.raises(ValueError, match=rf"\b{re.escape(named)}\b"):
        cls(**params)


def test_boundary_parameters_are_accepted():
    assert BatteryEnv(efficiency=1.0).efficiency == 1.0
    assert TankLevelEnv(setpoint=0.01).setpoint == 0.01
    assert BatteryEnv(hours=3, prices=[0.1, 0.2, 0.3]).max_steps == 3


def test_setpoint_range_is_as_documented():
    # (0, level_max]: a setpoint at the rim is allowed, above it or at the bottom is not.
    assert TankLevelEnv(setpoint=10.0).setpoint == 10.0
    for bad in (10.01, 0.0):
        with pytest.raises(ValueError, match="setpoint"):
            TankLevelEnv(setpoint=bad)


def test_make_env_unknown_name_lists_the_choices():
    with pytest.raises(ValueError, match="nope") as info:
        make_env("nope")
    for name in PLANTS:
        assert name in str(info.value)


# ------------------------------------------------------------------ actions
def test_nan_continuous_action_raises():
    env = TankLevelEnv(batch_size=3)
    td = env.reset()
    td["action"] = torch.tensor([[1.0], [float("nan")], [0.5]])
    with pytest.raises(ValueError, match="NaN"):
        env.step(td)


def test_out_of_range_continuous_action_is_clipped_to_the_valve_range():
    env = TankLevelEnv(batch_size=4)
    td = force_start(env, [5.0] * 4)
    td["action"] = torch.tensor([[5.0], [2.0], [-3.0], [0.0]])
    out = env.step(td)["next"]
    level, reward = out["level"][:, 0], out["reward"][:, 0]
    assert level[0] == level[1] and reward[0] == reward[1]  # 5 -> 2 (penalty on 2, not 5)
    assert level[2] == level[3] and reward[2] == reward[3]  # -3 -> 0
    assert level[0] > 5.0 > level[2]


@pytest.mark.parametrize(
    ("name", "params", "bad"),
    [
        ("tank", {"action_mode": "discrete"}, 5),
        ("tank", {"action_mode": "discrete"}, -1),
        ("battery", {}, 3),
        ("battery", {}, -1),
        ("gridworld", {}, 4),
        ("gridworld", {}, -1),
    ],
)
def test_out_of_range_discrete_action_raises(name, params, bad):
    env = make_env(name, batch_size=3, **params)
    td = env.reset()
    td["action"] = torch.tensor([0, bad, 1])
    with pytest.raises(ValueError, match="out of range"):
        env.step(td)


# ------------------------------------------------------------------ engineering extras
def test_measurement_noise_changes_only_the_observation():
    clean = TankLevelEnv(batch_size=16, seed=5)
    noisy = TankLevelEnv(batch_size=16, seed=5, measurement_noise_std=0.3)
    actions = random_actions(clean, 100, seed=3)
    a, b = drive(clean, actions), drive(noisy, actions)
    # the plant and the reward use the true level: identical
    assert torch.equal(a["next", "level"], b["next", "level"])
    assert torch.equal(a["next", "reward"], b["next", "reward"])
    # the observation reads the measured level: true level plus noise (clipped at the walls)
    measured = b["next", "observation"][..., 0]
    noise = measured - b["next", "level"][..., 0]
    assert torch.equal(a["next", "observation"][..., 0], a["next", "level"][..., 0])
    assert 0.25 < noise.std().item() < 0.35 and abs(noise.mean().item()) < 0.05
    torch.testing.assert_close(b["next", "observation"][..., 1], measured - 5.0)


def test_inflow_disturbance_moves_the_level_but_the_penalty_is_on_the_command():
    env = TankLevelEnv(batch_size=16, seed=5, inflow_disturbance_std=0.2)
    td = force_start(env, [5.0] * 16)
    td["action"] = torch.full((16, 1), 1.0)
    out = env.step(td)["next"]
    level = out["level"][:, 0]
    assert level.unique().numel() > 1  # the disturbance differs per plant
    expected = -((level - 5.0) ** 2) - 0.01 * 1.0**2
    torch.testing.assert_close(out["reward"][:, 0], expected)


def test_setpoint_steps_change_the_setpoint_at_the_given_step():
    env = TankLevelEnv(batch_size=2, setpoint_steps=[[10, 7.0], [50, 3.0]])
    td = env.reset()
    assert td["setpoint"].eq(5.0).all()
    out = drive(env, random_actions(env, 100, seed=1), td)
    # out[t] is the transition t -> t + 1: "setpoint" is in force at t, ("next", "setpoint") at t + 1
    t = torch.arange(100)
    expected = torch.where(t < 10, 5.0, torch.where(t < 50, 7.0, 3.0))
    assert torch.equal(out["setpoint"][..., 0], expected[:, None].expand(100, 2))
    assert torch.equal(out["next", "setpoint"][:-1, :, 0], out["setpoint"][1:, :, 0])
    # the reward of transition t is the level after it against the setpoint in force at t
    inflow = out["action"][..., 0]
    reward = -((out["next", "level"][..., 0] - out["setpoint"][..., 0]) ** 2) - 0.01 * inflow**2
    torch.testing.assert_close(out["next", "reward"][..., 0], reward)
    # and the observation carries the new setpoint
    obs = out["next", "observation"]
    torch.testing.assert_close(obs[..., 2], out["next", "setpoint"][..., 0])
    torch.testing.assert_close(obs[..., 1], obs[..., 0] - obs[..., 2])


def test_prices_list_replaces_the_chapter_profile():
    prices = [0.30 - 0.01 * h for h in range(24)]
    env = BatteryEnv(batch_size=2, prices=prices)
    out = drive(env, torch.ones((24, 2), dtype=torch.int64))  # hold: buy the base load
    np.testing.assert_allclose(out["price"][:, 0, 0], prices, rtol=1e-6)
    assert out["next", "reward"].sum((0, 2)).tolist() == pytest.approx([-sum(prices)] * 2, abs=1e-5)
    short = BatteryEnv(hours=3, prices=[0.1, 0.2, 0.3])
    out = drive(short, torch.ones((3, 1), dtype=torch.int64))
    assert out["next", "terminated"][-1].all() and not out["next", "done"][:-1].any()
    assert out["next", "reward"].sum().item() == pytest.approx(-0.6)
