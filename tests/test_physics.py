"""Plants declared from their physics (``tests/plants/``): the env, baselines and optimum they get.

The four plants (a heated room, two tanks in cascade, a CSTR, a warehouse counted once a day) are
declared in ``tests/plants/`` as a user would, outside the package; importing one registers it.
The tank declared from its physics (``tests/plants/tank_physics.py``) has the same optimum as the
shipped tank's own DP; a room with a heater and a fan (``tests/plants/vent_room.py``) is a plant
of two actuators; an office with a chiller (``tests/plants/office.py``) a reverse-acting loop.
"""

from __future__ import annotations

import importlib
import json
import logging
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torchrl.data import Bounded
from torchrl.envs.utils import check_env_specs

from rl4eng.errors import ConfigError
from rl4eng.evaluate import evaluate, reference_policies
from rl4eng.plants import (
    PLANTS,
    Param,
    PhysicsPlant,
    build_env,
    get_plant,
    make_env,
    register_plant,
)

pytestmark = pytest.mark.usefixtures("one_thread")

PLANT_DIR = Path(__file__).resolve().parent / "plants"
MODULES = {
    "heated_room": "heated_room",
    "two_tanks": "two_tanks",
    "cstr": "cstr",
    "warehouse": "warehouse",
}
#: test plants of one test each: the tank declared from its physics, a plant of two actuators, a
#: cooling loop, a week with the hour of the day as a feature, a rare and steep cost.
EXTRA = ("tank_physics", "vent_room", "office", "pool", "water_tower")


@pytest.fixture(scope="module")
def plants():
    """The test plants, registered for this module only (other tests walk the registry)."""
    sys.path.insert(0, str(PLANT_DIR))
    try:
        for module in [*MODULES.values(), *EXTRA]:
            importlib.import_module(module)
        yield {name: get_plant(name) for name in MODULES}
    finally:
        from hydra.core.config_store import ConfigStore

        group = ConfigStore.instance().repo.get("env", {})
        for name in [*MODULES, *EXTRA]:
            PLANTS.pop(name, None)
            for entry in (f"{name}.yaml", f"{name}_schema.yaml"):
                group.pop(entry, None)
        for module in [*MODULES.values(), *EXTRA]:
            sys.modules.pop(module, None)
        sys.path.remove(str(PLANT_DIR))


# ---------------------------------------------------------------------------------- declaration
def test_each_test_plant_is_one_short_file():
    for module in [*MODULES.values(), *EXTRA]:
        lines = (PLANT_DIR / f"{module}.py").read_text().splitlines()
        assert len(lines) <= 80, (module, len(lines))


def _declare(**overrides):
    """A declaration class with ``overrides`` (name left out: it is not generated)."""
    body = {
        "states": {"x": (0.0, 1.0)},
        "actions": {"u": (0.0, 1.0)},
        "measured": "x",
        "starts": {"x": (0.0, 1.0)},
        "setpoint": Param(0.5, "wanted x"),
        "derivatives": lambda self, s, a, p: {"x": a["u"] - s["x"]},
        "reward": lambda self, s, a, n, p: -((n["x"] - p.setpoint) ** 2),
        "name": "probe_plant",
    }
    body.update(overrides)
    return type("Probe", (PhysicsPlant,), body)


@pytest.mark.parametrize(
    ("overrides", "says"),
    [
        ({"measured": "y"}, "measured='y' is not a state"),
        ({"starts": {}}, "`starts` has no range for ['x']"),
        ({"states": {"x": (1.0, 0.0)}}, "give (low, high) with low < high"),
        ({"states": {"observation": (0.0, 1.0)}, "measured": "observation"}, "not allowed"),
        ({"step": lambda self, s, a, p: s}, "exactly one of `derivatives"),
        ({"integrator": "rk45"}, "integrator='rk45'"),
        ({"horizon": Param(3, "steps")}, "takes a name the env uses"),
        ({"gain": Param(doc="a gain")}, "Param 'gain' has no default"),
        ({"starts": {"x": (0.0, 2.0)}}, "must lie within its bounds"),
        ({"actions": {"u": (0.0, 1.0), "v": (0.0, 1.0)}}, "drive one actuator of ['u', 'v']"),
        ({"pid_actuator": "w"}, "pid_actuator='w' is not an action"),
        ({"pid_gains": (1.0, 0.1)}, "pid_gains=(1.0, 0.1): give (kp, ki, kd), three numbers"),
        ({"units": {"y": "m"}}, "units names ['y']: give units of the states and actions only"),
        ({"dp_points": 1}, "dp_points=1: give whole numbers of grid points >= 2"),
        ({"dp_points": (11, 11)}, "dp_points=(11, 11): give one number of points per state (1)"),
        ({"features": {"hour": (0.0, 24.0)}}, "write `feature_values(state, p)` together"),
        ({"feature_values": lambda self, s, p: {}}, "declare `features = {name: (low, high)}`"),
        ({"features": {"hour": (24.0, 0.0)}}, "feature 'hour' has bounds (24.0, 0.0)"),
        ({"features": {"u": (0.0, 1.0)}}, "features ['u'] share a name with a state or an action"),
        (
            {
                "actions": {"u": (0.0, 1.0), "v": (0.0, 1.0)},
                "pid_actuator": "u",
                "pid_hold": {"v": 2},
            },
            "pid_hold['v']=2 must lie within its bounds",
        ),
    ],
)
def test_a_declaration_that_cannot_work_is_refused_at_once(overrides, says):
    with pytest.raises(TypeError) as info:
        _declare(**overrides)
    assert says in str(info.value) and "\n" not in str(info.value)


def _hour_of(self, s, p):
    return {"hour": torch.remainder(p.t.float(), 24.0), "load": 2.0}


def test_declared_features_end_the_observation_and_its_bounds():
    from torchrl.envs.utils import check_env_specs

    plant = _declare(
        features={"hour": (0.0, 24.0), "load": (0.0, 5.0)},
        feature_values=_hour_of,
        horizon=30,
    )()
    env = plant.env_cls(batch_size=3, seed=0)
    check_env_specs(env)
    spec = env.observation_spec["observation"]
    assert spec.shape[-1] == 6  # x, setpoint, error, time, then hour and load
    assert spec.space.low[0, 4:].tolist() == [0.0, 0.0] and spec.space.high[0, 4:].tolist() == [
        24.0,
        5.0,
    ]
    rollout = env.rollout(26, break_when_any_done=False)
    observed = rollout["next", "observation"][0, :, 4:]
    assert observed[:, 0].tolist() == [float(t % 24) for t in range(1, 27)]
    assert observed[:, 1].eq(2.0).all()
    # the default agents read them, standardised from the declared bounds
    from rl4eng.agents import make_agent
    from rl4eng.agents.dqn import DQNConfig
    from rl4eng.agents.ppo import PPOConfig

    for algo, cfg, mode in (("ppo", PPOConfig, "continuous"), ("dqn", DQNConfig, "discrete")):
        env = plant.env_cls(batch_size=3, seed=0, action_mode=mode)
        agent = make_agent(algo, env, cfg(hidden=[8], reward_scale=1.0))
        norm = next(m for m in agent.modules() if type(m).__name__ == "ObservationNorm")
        assert norm.loc.shape[-1] == 6  # ObservationNorm: (x - loc) * scale
        torch.testing.assert_close(norm.loc[-2:], torch.tensor([12.0, 2.5]))
        assert env.action_spec.is_in(agent.eval_policy(env.reset())["action"])


@pytest.mark.parametrize(
    ("days", "features", "noted"), [(3, False, True), (3, True, False), (1, False, False)]
)
def test_a_plant_varying_over_days_without_the_hour_gets_a_note(caplog, days, features, noted):
    overrides = {"features": {"hour": (0.0, 24.0)}, "feature_values": _hour_of} if features else {}
    plant = _declare(time_varying=True, dt=3600.0, horizon=24 * days, **overrides)()
    with caplog.at_level("WARNING", logger="rl4eng.plants.physics"):
        plant.env_cls(batch_size=2, seed=0)
    notes = [r.getMessage() for r in caplog.records if "time of day" in r.getMessage()]
    assert len(notes) == noted
    if noted:
        assert notes[0].startswith("probe_plant varies in time over an episode of 3 days")


@pytest.mark.parametrize(
    ("values", "says"),
    [
        (lambda self, s, p: {}, "Probe.feature_values() gave no ['hour']: return a value"),
        (
            lambda self, s, p: {"hour": torch.zeros(4, 2)},
            "Probe.feature_values() returned shapes {'hour': (4, 2)} for a batch of (4,)",
        ),
        (
            lambda self, s, p: {"hour": s["x"] / 0.0},
            "Probe.feature_values() gave a non-finite value",
        ),
    ],
)
def test_features_that_cannot_be_observed_are_a_one_line_plant_error(values, says):
    from rl4eng.errors import PlantError

    plant = _declare(features={"hour": (0.0, 24.0)}, feature_values=values)()
    env = plant.env_cls(batch_size=4, seed=0)
    with pytest.raises(PlantError) as info:
        env.reset()
    assert says in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize(
    ("overrides", "says"),
    [
        (
            {"reward": lambda self, s, a, n, p: -(n["x"] ** 2).unsqueeze(-1)},
            "Probe.reward() returned shape (4, 1) for states of shape (4,): return one value per "
            "plant",
        ),
        (
            {"derivatives": lambda self, s, a, p: {"x": (a["u"] - s["x"]).unsqueeze(-1)}},
            "Probe.derivatives() gave x of shape (4, 1) for states of shape (4,): return one value",
        ),
        (
            {"derivatives": lambda self, s, a, p: {"y": a["u"] - s["x"]}},
            "Probe.derivatives() has no rate for ['x'] (it returned ['y'])",
        ),
        (
            {"derivatives": lambda self, s, a, p: {"x": torch.log(s["x"] - 2.0)}},
            "Probe.derivatives() gave a non-finite x at step 0 from x=",
        ),
        (
            {"reward": lambda self, s, a, n, p: 1.0 / (n["x"] - n["x"])},
            "Probe.reward() gave a non-finite reward at step 0",
        ),
    ],
)
def test_physics_that_cannot_be_stepped_is_a_one_line_plant_error(overrides, says):
    """A reward or rate of the wrong shape, a missing rate, a NaN or an infinity stops the first
    step with one line naming the plant's method, not a broadcast or a NaN further on."""
    from rl4eng.errors import PlantError

    plant = _declare(**overrides)()
    env = plant.env_cls(batch_size=4, seed=0)
    td = env.reset()
    td["action"] = torch.full((4, 1), 0.5)
    with pytest.raises(PlantError) as info:
        env.step(td)
    assert says in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize(
    ("overrides", "method"),
    [
        ({"reward": lambda self, s, a, n, p: -n["x"] * (p.t >= 3)}, "reward"),
        ({"derivatives": lambda self, s, a, p: {"x": a["u"] * (p.t < 3) - s["x"]}}, "derivatives"),
    ],
)
def test_a_plant_that_reads_the_time_must_say_it_is_time_varying(overrides, method):
    """The planners solve a time-invariant plant's step once for every step to go: a reward or
    physics that reads p.t without time_varying = True would get a silently wrong optimum."""
    from rl4eng.errors import PlantError

    with pytest.raises(PlantError) as info:
        _declare(**overrides)().env_cls(batch_size=2, seed=0)
    assert str(info.value) == (
        f"Probe.{method}() reads p.t, but the plant is not declared time_varying: its optimum "
        "and MPC would solve every step as the first; add time_varying = True to the class"
    )
    _declare(**overrides, time_varying=True)().env_cls(batch_size=2, seed=0)  # declared: fine


@pytest.mark.parametrize(
    ("overrides", "says"),
    [
        (
            {"derivatives": lambda self, s, a, p: {"x": a["u"] - float(s["x"].mean())}},
            "Probe.derivatives() gives a plant another x rate beside a second plant than alone",
        ),
        (
            {"reward": lambda self, s, a, n, p: -((n["x"] - n["x"].mean()) ** 2) - a["u"]},
            "Probe.reward() gives a plant another reward beside a second plant than alone",
        ),
    ],
)
def test_physics_that_mixes_the_plants_of_a_batch_is_refused(overrides, says):
    """A mean or a float() over the batch makes every result depend on how many plants run
    side by side; plant 0 of two is compared with plant 0 alone when the first env is made."""
    from rl4eng.errors import PlantError

    with pytest.raises(PlantError, match=re.escape(says)):
        _declare(**overrides)().env_cls(batch_size=2, seed=0)


@pytest.mark.parametrize(
    ("start", "says"),
    [
        (lambda self, shape, g, p: {"x": torch.full(shape, 5.0)}, "Probe.start() gave x=5 outside"),
        (lambda self, shape, g, p: {"x": torch.zeros(3)}, "gave x of shape (3,) for a batch of"),
        (lambda self, shape, g, p: {}, "Probe.start() returned no value for ['x']"),
    ],
)
def test_starts_of_the_plants_own_that_cannot_be_used_are_one_line(start, says):
    """A start() whose states lie outside their bounds (silently clipped before), have another
    shape than the batch, or are missing: one line naming start()."""
    from rl4eng.errors import PlantError

    with pytest.raises(PlantError) as info:
        _declare(start=start)().env_cls(batch_size=2, seed=0).reset()
    assert says in str(info.value) and "\n" not in str(info.value)


def test_a_misspelt_parameter_in_the_physics_is_named_with_the_close_one():
    plant = _declare(
        gain=Param(2.0, "a gain"),
        derivatives=lambda self, s, a, p: {"x": p.gian * a["u"] - s["x"]},
    )()
    with pytest.raises(
        AttributeError,
        match=r"p.gian is not a parameter of this plant: did you "
        r"mean p.gain\? it has gain, setpoint, t",
    ):
        plant.env_cls(batch_size=2, seed=0)  # its first call of the physics


def test_a_plant_error_inside_the_pid_tuner_reaches_the_user_as_raised():
    """scipy's search rewrites an objective's ValueError into a message about its map; the
    tuner hands the plant's own error on."""
    from rl4eng.errors import PlantError
    from rl4eng.plants.physics_baselines import tuned_gains

    plant = _declare(
        derivatives=lambda self, s, a, p: {"x": torch.log(s["x"] - 2.0)}, name="nan_probe"
    )()
    with pytest.raises(PlantError, match="derivatives\\(\\) gave a non-finite x"):
        tuned_gains(plant, plant.env_cls(batch_size=4, seed=0), seed=0)


@pytest.mark.parametrize(
    ("sign", "gains", "agree"),
    [(1.0, (2.0, 0.1, 0.0), True), (-1.0, (-2.0, -0.1, 0.0), True), (-1.0, (2.0, 0.1, 0.0), False)],
)
def test_declared_gains_that_act_against_the_loop_are_named_with_the_fix(
    sign, gains, agree, caplog
):
    """A cooling loop (more actuator lowers the measured state) declared with a heating loop's
    gains gets one warning naming the flipped gains; gains of the loop's sign get none."""
    from rl4eng.plants.physics_baselines import pid_gains

    plant = _declare(
        derivatives=lambda self, s, a, p: {"x": sign * a["u"] - 0.1 * s["x"]},
        pid_gains=gains,
        name=f"sign_probe_{'up' if sign > 0 else 'down'}_{gains[0]:+g}",
    )()
    env = plant.env_cls(batch_size=4, seed=0)
    with caplog.at_level(logging.WARNING, logger="rl4eng.plants.physics_baselines"):
        assert pid_gains(plant, env, tune_seed=0) == gains
        assert pid_gains(plant, env, tune_seed=0) == gains  # checked once
    warned = [r.getMessage() for r in caplog.records if "act against the loop" in r.getMessage()]
    if agree:
        assert warned == []
    else:
        assert warned == [
            f"{plant.name}.pid_gains=(2, 0.1, 0) act against the loop (more u lowers x): pid will "
            "run away from the setpoint and every score is measured from it; give "
            "pid_gains=(-2, -0.1, 0), or leave pid_gains out to use the tuned PID"
        ]


@pytest.mark.parametrize("mode", ["continuous", "discrete"])
def test_the_pids_drive_one_actuator_and_hold_the_others(mode):
    from rl4eng.plants.physics_baselines import make_pid, reverse_acting

    plant = _declare(
        actions={"fan": (0.0, 2.0), "u": (0.0, 1.0)},
        derivatives=lambda self, s, a, p: {"x": a["u"] - a["fan"] * s["x"]},
        pid_actuator="u",
        pid_hold={"fan": 0.4},
        dt=0.1,
        horizon=5,
    )()
    env = plant.env_cls(batch_size=64, seed=0, action_mode=mode)
    td = env.reset()
    action = make_pid(plant, env, (2.0, 0.0, 0.0))(td)["action"]
    values = env.action_values[action] if mode == "discrete" else action
    wanted = (2.0 * (0.5 - td["x"][:, 0])).clamp(0.0, 1.0)
    if mode == "discrete":  # five levels: the fan at 0.5 (the level nearest 0.4), u nearest
        assert bool((values[:, 0] == 0.5).all())
        levels = torch.linspace(0.0, 1.0, 5)
        wanted = levels[(wanted.unsqueeze(-1) - levels).abs().argmin(-1)]
    else:
        assert bool((values[:, 0] == 0.4).all())
    torch.testing.assert_close(values[:, 1], wanted)
    assert not reverse_acting(plant, env)  # more u raises x, the fan held


def test_params_check_their_range_and_type_in_one_line(plants):
    with pytest.raises(ConfigError, match=r"^env\.capacity=-1\.0 is out of range: it must be > 0$"):
        build_env({"name": "heated_room", "capacity": -1.0})
    with pytest.raises(ConfigError, match=r"^env\.capacity='big' is invalid: it must be a number$"):
        build_env({"name": "heated_room", "capacity": "big"})
    with pytest.raises(ConfigError, match="setpoint=50 is out of range: it must lie in the"):
        build_env({"name": "heated_room", "setpoint": 50.0})
    with pytest.raises(ConfigError, match="env.action_levels=1 is invalid"):
        build_env({"name": "heated_room", "action_levels": 1})
    with pytest.raises(ConfigError, match="env.colour is not a parameter of the heated_room plant"):
        build_env({"name": "heated_room", "colour": 1})


def test_the_config_group_and_help_come_from_the_param_table(plants):
    import dataclasses

    from rl4eng.config import env_schema
    from rl4eng.help import docstring_args

    env_cls = plants["heated_room"].env_cls
    fields = {f.name: f.default for f in dataclasses.fields(env_schema(env_cls))}
    assert fields["capacity"] == 0.5 and fields["setpoint"] == 21.0
    assert fields["action_mode"] == "continuous" and fields["horizon"] == 48
    docs = docstring_args(env_cls)
    assert docs["capacity"] == "heat capacity of air and furniture (kWh/K) (> 0)"
    assert "action_levels" in docs


def test_gymnasium_makes_a_declared_plant(plants):
    gymnasium = pytest.importorskip("gymnasium")
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make("rl4eng/HeatedRoom-v0", outdoor=0.0)
    check_env(env.unwrapped)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (4,)


# ---------------------------------------------------------------------------------- the env
@pytest.mark.parametrize("name", list(MODULES))
@pytest.mark.parametrize("mode", ["continuous", "discrete"])
def test_env_specs_and_bounded_observation(plants, name, mode):
    env = make_env(name, batch_size=5, seed=3, action_mode=mode)
    check_env_specs(env)
    spec = env.observation_spec["observation"]
    assert isinstance(spec, Bounded)
    td = env.rollout(env.max_steps, break_when_any_done=False)
    observation = td["next", "observation"]
    low, high = spec.space.low[0], spec.space.high[0]
    assert bool((observation >= low).all() and (observation <= high).all())
    plant = plants[name]
    for state, (low, high) in plant.states.items():
        assert bool((td["next", state] >= low).all() and (td["next", state] <= high).all())
    assert bool(td["next", "done"][:, -1].all()) and not bool(td["next", "done"][:, :-1].any())
    if mode == "discrete":
        levels = env.action_levels ** len(plant.actions)
        assert env.action_values.shape == (levels, len(plant.actions))
        assert env.n_actions == levels


def test_batching_seeding_and_partial_reset(plants):
    one = make_env("two_tanks", batch_size=8, seed=11).reset()
    two = make_env("two_tanks", batch_size=8, seed=11).reset()
    other = make_env("two_tanks", batch_size=8, seed=12).reset()
    assert torch.equal(one["level_1"], two["level_1"])
    assert not torch.equal(one["level_1"], other["level_1"])
    env = make_env("two_tanks", batch_size=4, seed=0)
    td = env.reset()
    td["action"] = torch.full((4, 1), 30.0)
    td = env.step(td)["next"]
    before = td["level_2"].clone()
    mask = torch.tensor([True, False, True, False]).unsqueeze(-1)
    reset = env.reset(td.set("_reset", mask))
    assert torch.equal(reset["level_2"][~mask[:, 0]], before[~mask[:, 0]])
    assert (
        reset["step_count"][mask[:, 0]].eq(0).all() and reset["step_count"][~mask[:, 0]].eq(1).all()
    )


def test_the_step_model_is_the_env_step(plants):
    plant = plants["cstr"]
    env = make_env("cstr", batch_size=6, seed=1)
    td = env.reset()
    action = torch.linspace(285.0, 315.0, 6).unsqueeze(-1)
    state = torch.cat([td[name] for name in plant.state_names], dim=-1).double()
    model = plant.step_model(env)
    new, reward = model.step(state, action.double(), torch.zeros(6, dtype=torch.int64))
    out = env.step(td.set("action", action))["next"]
    env_new = torch.cat([out[name] for name in plant.state_names], dim=-1).double()
    torch.testing.assert_close(new, env_new, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(reward, out["reward"][:, 0].double(), rtol=1e-4, atol=1e-3)


def test_discrete_time_physics_a_setpoint_in_time_and_starts_of_its_own(plants):
    plant = plants["warehouse"]
    env = make_env("warehouse", batch_size=4000, seed=5)
    td = env.reset()
    low, high = plant.starts["stock"]
    share = (td["stock"] - low) / (high - low)
    assert bool(((share >= 0) & (share <= 1)).all())
    # the author's start, a triangle: 4% in the outer tenths, where a uniform draw puts 20%
    assert float(((share < 0.1) | (share > 0.9)).double().mean()) < 0.08
    again = make_env("warehouse", batch_size=4000, seed=5).reset()
    assert torch.equal(again["stock"], td["stock"])
    order, setpoints = torch.full((4000, 1), 10.0), [float(td["setpoint"][0])]
    for day in range(7):
        stock = td["stock"].clone()
        demand = 25.0 * (1.0 + 0.6 * math.sin(2 * math.pi * day / 7))
        td = env.step(td.set("action", order))["next"]
        # the author's step, the stock held within its bounds (what is not there is not sold)
        torch.testing.assert_close(td["stock"], (stock + 10.0 - demand).clamp(0.0, 300.0))
        unmet = (demand - stock - 10.0).clamp(min=0.0)
        torch.testing.assert_close(td["reward"], -0.02 * td["stock"] - unmet)
        setpoints.append(float(td["setpoint"][0]))
    assert setpoints == [60.0] * 4 + [110.0] + [60.0] * 3  # the setpoint method, day by day
    # the planners' model is the env's step, day by day
    state = torch.linspace(0.0, 300.0, 7).double().unsqueeze(-1)
    days = torch.arange(7)
    new, reward = plant.step_model(env).step(state, torch.full((7, 1), 10.0).double(), days)
    demand = 25.0 * (1.0 + 0.6 * torch.sin(2 * math.pi * days.double() / 7))
    torch.testing.assert_close(new[:, 0], (state[:, 0] + 10.0 - demand).clamp(0.0, 300.0))
    torch.testing.assert_close(reward, -0.02 * new[:, 0] - (demand - state[:, 0] - 10).clamp(min=0))


@pytest.mark.parametrize(
    ("span", "unit"), [(3.0, "s"), (600.0, "s"), (14_400.0, "min"), (86_400.0, "h"), (2.4e6, "day")]
)
def test_the_figure_reads_time_in_a_unit_of_the_episodes_length(span, unit):
    from rl4eng.plants.physics_baselines import time_unit

    scale, name = time_unit(span)
    assert name == unit and 1.0 <= span / scale <= 600.0


# ---------------------------------------------------------------------------------- baselines, optimum
@pytest.fixture(scope="module")
def evaluated(plants):
    out = {}
    for name in MODULES:
        env = make_env(name)
        policies = reference_policies(env)
        out[name] = (env, policies, evaluate(policies, env, episodes=200).summary())
    return out


@pytest.mark.slow
@pytest.mark.parametrize("name", list(MODULES))
def test_every_baseline_and_the_optimum_come_from_the_declaration(plants, evaluated, name):
    env, policies, summary = evaluated[name]
    assert {"pid", "pid_tuned", "mpc", "random", "optimal"} <= set(summary)
    optimum = summary["optimal"]["return_mean"]
    # The optimum is known to within its grid's error: what halving the grid step changed.
    slack = plants[name].refinement(env).change
    for policy, entry in summary.items():
        assert entry["return_mean"] <= optimum + slack, (policy, entry["return_mean"], slack)
    # The tuned PID beats the author's, and no PID is optimal (the problems are not trivial).
    assert summary["pid_tuned"]["return_mean"] >= summary["pid"]["return_mean"]
    assert summary["pid_tuned"]["score"] < 0.999


@pytest.mark.slow
@pytest.mark.parametrize("name", list(MODULES))
def test_the_optimum_passes_its_refinement_check(plants, evaluated, name):
    env = evaluated[name][0]
    plant = plants[name]
    refinement = plant.refinement(env)
    assert refinement.exact, refinement.label
    assert plant.optimum_is_exact(env) and plant.optimum_label(env) == "optimal"
    assert plant.optimum_note(env) is None


@pytest.mark.slow
def test_the_trajectory_figure(plants, evaluated, tmp_path):
    env, policies, _ = evaluated["two_tanks"]
    shown = evaluate(policies, env, episodes=2, keep_trajectories=True)
    trajectories = {n: r.trajectory for n, r in shown.results.items()}
    alive = {n: r.alive for n, r in shown.results.items()}
    (path,) = plants["two_tanks"].plot_trajectories(
        env.with_batch(1), trajectories, alive, tmp_path, policies=policies
    )
    assert path.name == "trajectories.png" and path.stat().st_size > 10_000


@pytest.mark.slow
def test_the_tank_declared_from_its_physics_has_the_tanks_optimum(plants):
    from rl4eng.plants.tank import TankOptimal

    declared = make_env("tank_physics")
    tank = make_env("tank")
    ours = evaluate({"optimal": get_plant("tank_physics").optimum(declared)}, declared)
    theirs = evaluate({"optimal": TankOptimal(tank, oracle=True)}, tank)
    mine = float(ours.results["optimal"].returns.double().mean())
    shipped = float(theirs.results["optimal"].returns.double().mean())
    assert abs(mine - shipped) <= 1e-4, (mine, shipped)
    assert get_plant("tank_physics").refinement(declared).exact


# ---------------------------------------------------------------------------------- commands
def _command(
    module: str, *args: str, cwd: Path, plugin: str = "heated_room", folder: Path = PLANT_DIR
) -> subprocess.CompletedProcess:
    """``python -m module args`` with the plant module ``plugin`` of ``folder`` loaded."""
    env = {
        **os.environ,
        "RL4ENG_PLUGINS": plugin,
        "PYTHONPATH": os.pathsep.join([str(folder), os.environ.get("PYTHONPATH", "")]),
    }
    return subprocess.run(
        [sys.executable, "-m", module, *args],
        env=env,
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=600,
    )


@pytest.mark.slow
def test_evaluate_a_plugin_plant_from_the_command_line(tmp_path):
    out = tmp_path / "room"
    done = _command("rl4eng.evaluate", "env=heated_room", f"hydra.run.dir={out}", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    results = json.loads((out / "results.json").read_text())
    assert {"pid", "pid_tuned", "mpc", "random", "optimal"} <= set(results["policies"])
    assert results["optimal_is_exact"] is True
    assert results["provenance"]["plant_source"]["module"] == "heated_room"
    assert (out / "trajectories.png").stat().st_size > 10_000
    bad = _command("rl4eng.evaluate", "env=heated_room", "env.capacity=0", cwd=tmp_path)
    assert bad.returncode == 2
    assert bad.stderr.strip() == "rl4eng: error: env.capacity=0.0 is out of range: it must be > 0"


@pytest.mark.slow
@pytest.mark.parametrize("command", [["rl4eng.evaluate"], ["rl4eng.train", "algo=dqn"]])
def test_physics_that_breaks_down_is_one_line_from_the_command_line(tmp_path, command):
    """A user's room whose physics takes the log of a negative number: evaluate and train stop
    with one line naming the method, the state and the step, exit 1, and no result."""
    source = (PLANT_DIR / "heated_room.py").read_text()
    broken = source.replace('name = "heated_room"', 'name = "log_room"').replace(
        "heat_loss = (state", "heat_loss = torch.log(state['temperature'] - 30.0) + (state"
    )
    assert broken != source and "torch.log" in broken
    (tmp_path / "log_room.py").write_text(broken)
    out = tmp_path / "run"
    done = _command(
        *command,
        "env=log_room",
        f"hydra.run.dir={out}",
        cwd=tmp_path,
        plugin="log_room",
        folder=tmp_path,
    )
    assert done.returncode == 1, done.stderr
    last = done.stderr.strip().splitlines()[-1]
    assert last.startswith(
        "rl4eng: error: HeatedRoom.derivatives() gave a non-finite temperature at step 0 from "
        "temperature="
    ), done.stderr
    assert "Traceback" not in done.stderr
    assert not (out / "results.json").exists()


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["ppo", "dqn", "qlearning"])
def test_every_algorithm_trains_on_a_declared_plant_with_defaults(tmp_path, algo):
    out = tmp_path / algo
    done = _command(
        "rl4eng.train",
        "env=heated_room",
        f"algo={algo}",
        "algo.total_frames=2048",
        "progress=false",
        "eval.episodes=10",
        "periodic_eval_episodes=5",
        f"hydra.run.dir={out}",
        cwd=tmp_path,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    results = json.loads((out / "results.json").read_text())
    assert results["algo"] == algo and algo in results["policies"]


@pytest.mark.slow
def test_a_checkpoint_judged_after_its_plant_file_was_edited_says_so(tmp_path):
    """The run's results.json records the plugin's file; evaluate checkpoint=RUN after an edit of
    the file prints one note naming it (the agent is judged on the physics as it is now)."""
    (tmp_path / "my_room.py").write_text(
        (PLANT_DIR / "heated_room.py").read_text().replace('"heated_room"', '"my_room"')
    )

    def command(module, *args):
        return _command(module, *args, cwd=tmp_path, plugin="my_room", folder=tmp_path)

    run = tmp_path / "run"
    trained = command(
        "rl4eng.train",
        "env=my_room",
        "algo=qlearning",
        "algo.total_frames=2048",
        "progress=false",
        "eval.episodes=10",
        "eval.plots=false",
        f"hydra.run.dir={run}",
    )
    assert trained.returncode == 0, trained.stderr[-2000:]
    same = command("rl4eng.evaluate", f"checkpoint={run}", "eval.episodes=10", "eval.plots=false")
    assert same.returncode == 0, same.stderr[-2000:]
    assert "changed since this agent was trained" not in same.stdout
    path = tmp_path / "my_room.py"
    path.write_text(path.read_text().replace("Param(5.0,", "Param(4.0,"))  # the outdoor default
    edited = command("rl4eng.evaluate", f"checkpoint={run}", "eval.episodes=10", "eval.plots=false")
    assert edited.returncode == 0, edited.stderr[-2000:]
    lines = [x for x in edited.stdout.splitlines() if "changed since this agent was trained" in x]
    assert len(lines) == 1 and lines[0].startswith("note: my_room.py changed since"), lines


def test_bench_plants_names_a_missing_plant_module(tmp_path, capsys):
    from rl4eng.bench import plants as bench

    with pytest.raises(SystemExit) as info:
        bench.main(
            ["--plants", "no_such_plant", "--plants-dir", str(PLANT_DIR), "--out", str(tmp_path)]
        )
    assert info.value.code == 2
    assert "no module no_such_plant.py in" in capsys.readouterr().err


@pytest.mark.slow
def test_bench_plants_runs_and_judges_against_the_tuned_pid(tmp_path):
    out = tmp_path / "bench"
    page = tmp_path / "docs" / "guide" / "your-plant.md"
    page.parent.mkdir(parents=True)
    page.write_text(
        "before\n<!-- generated by python -m rl4eng.bench plants: begin -->\nold\n"
        "<!-- generated by python -m rl4eng.bench plants: end -->\nafter\n"
    )
    args = [
        "--docs",
        str(tmp_path / "docs"),
        "--tiny",
        "--seeds",
        "1",
        "--plants",
        "heated_room",
        "--algos",
        "ppo",
        "--out",
        str(out),
    ]
    done = _command("rl4eng.bench", "plants", *args, cwd=tmp_path)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    targets = (out / "targets.md").read_text()
    assert "| heated_room | ppo |" in targets and "P(> `pid_tuned`)" in targets
    timings = json.loads((out / "timings.json").read_text())
    assert timings["heated_room_ppo_0"]["exit"] == 0 and timings["heated_room_ppo_0"]["seconds"] > 0
    # The training loop's own time beside the whole command's (which holds it).
    train_s = timings["heated_room_ppo_0"]["train_seconds"]
    assert 0 < train_s < timings["heated_room_ppo_0"]["seconds"]
    assert "training (s, mean)" in targets and f"| {train_s:.1f} |" in targets
    # The bench writes its table into the docs page, between the markers only.
    text = page.read_text()
    assert text.startswith("before\n") and text.endswith("after\n") and "old" not in text
    assert "| heated_room | ppo |" in text and "python -m rl4eng.bench plants --seeds 1" in text


@pytest.mark.slow
def test_a_plant_of_three_states_scores_against_its_best_baseline(caplog):
    class ThreeTanks(PhysicsPlant):
        """Three linear tanks in series (a test of the no-optimum path)."""

        states = {"h1": (0.0, 2.0), "h2": (0.0, 2.0), "h3": (0.0, 2.0)}
        actions = {"pump": (0.0, 1.0)}
        measured = "h3"
        starts = {"h1": (0.0, 1.0), "h2": (0.0, 1.0), "h3": (0.0, 1.0)}
        dt, horizon, substeps, integrator = 1.0, 10, 1, "euler"
        pid_gains = (1.0, 0.1, 0.0)
        mpc_horizon = 10
        setpoint = Param(1.0, "wanted h3")
        name = "three_tanks_probe"

        def derivatives(self, s, a, p):
            return {"h1": a["pump"] - s["h1"], "h2": s["h1"] - s["h2"], "h3": s["h2"] - s["h3"]}

        def reward(self, s, a, n, p):
            return -((n["h3"] - p.setpoint) ** 2)

    plant = ThreeTanks()
    env = plant.env_cls(batch_size=4)
    assert not plant.has_optimum(env) and not plant.optimum_is_exact(env)
    with caplog.at_level(logging.INFO, logger="rl4eng.plants.physics_baselines"):
        label = plant.optimum_label(env)
        assert label.startswith("optimal (none: the best baseline, ") and "random" not in label
        assert "No optimum" in plant.optimum_note(env)
        td = plant.optimum(env)(env.reset())
    assert td["action"].shape == (4, 1)
    # Its MPC is TorchRL's CEM planner, much slower than a DP: said once, before the wait.
    said = [r.getMessage() for r in caplog.records if "CEM planner" in r.getMessage()]
    assert len(said) == 1 and said[0].startswith("mpc of three_tanks_probe: 3 states, no DP grid")
    # One planner per plant and parameter set: where the best baseline is the mpc, the table's
    # `mpc` and `optimal` are one object, which the harness evaluates once.
    mpc = plant.baselines(env, tune_seed=7)["mpc"]
    assert mpc is plant.baselines(plant.env_cls(batch_size=9), tune_seed=1)["mpc"]
    assert mpc is not plant.baselines(plant.env_cls(batch_size=4, setpoint=0.5), tune_seed=7)["mpc"]
    assert label == "optimal (none: the best baseline, mpc)" and plant.optimum(env) is mpc


def test_the_agents_reward_scale_is_calibrated_on_the_plants_pid(plants):
    # On the ventilated room random actions cost about 20 times the PID's (an open fan chills
    # the room): the scale comes from the PID's episodes from the same starts.
    from rl4eng.agents.normalize import calibrate
    from rl4eng.plants.physics_baselines import reference_pid
    from rl4eng.random_policy import RandomPolicy

    env = make_env("vent_room", batch_size=2)
    rng = torch.get_rng_state()
    calibration = calibrate(env, gamma=1.0, plants=64, seed=5)
    assert torch.equal(torch.get_rng_state(), rng)
    assert calibration.reward_source == "controller"

    def rms_to_go(policy_of):
        copy = env.with_batch(64, seed=5)
        rollout = copy.rollout(copy.max_steps, policy_of(copy), break_when_any_done=False)
        rewards = rollout["next", "reward"][..., 0].double()
        return float(rewards.flip(-1).cumsum(-1).flip(-1).pow(2).mean().sqrt())

    pid = rms_to_go(lambda copy: reference_pid(get_plant("vent_room"), copy))
    assert calibration.reward_scale == pytest.approx(1.0 / pid)
    random = rms_to_go(lambda copy: RandomPolicy(copy, seed=5))
    assert calibration.reward_scale > 10.0 / random
    # DQN's default caps the controller's factor at 6 times random actions' (35 times here).
    from rl4eng.agents.dqn import DQNConfig
    from rl4eng.agents.normalize import CONTROLLER_FACTOR_CAP, DQN_CONTROLLER_CAP
    from rl4eng.agents.ppo import PPOConfig

    assert (DQNConfig().controller_cap, PPOConfig().controller_cap) == (
        DQN_CONTROLLER_CAP,
        CONTROLLER_FACTOR_CAP,
    )
    capped = calibrate(env, gamma=1.0, plants=64, seed=5, controller_cap=DQN_CONTROLLER_CAP)
    assert capped.reward_source == "controller"
    assert capped.reward_scale == pytest.approx(DQN_CONTROLLER_CAP / random)
    assert torch.equal(capped.loc, calibration.loc)
    with pytest.raises(ConfigError, match=r"^algo.controller_cap=0.0 is invalid: it must be > 0$"):
        DQNConfig(controller_cap=0.0)


def test_the_agents_learn_a_declared_plants_horizon_as_the_objectives_end(plants):
    # The score is the return over `horizon` steps: the episode's last step is the end of the
    # objective for the agents' value targets (no bootstrap beyond it); the chapter tank's is
    # a time limit, bootstrapped as before.
    from rl4eng.agents import make_agent
    from rl4eng.agents.dqn import DQNConfig
    from rl4eng.agents.ppo import PPOConfig
    from rl4eng.plants import TankLevelEnv
    from rl4eng.random_policy import RandomPolicy

    room = make_env("heated_room", batch_size=3, action_mode="discrete")
    tank = TankLevelEnv(batch_size=3, action_mode="discrete")
    assert PPOConfig().resolved(room).horizon_terminal and PPOConfig().resolved(room).gamma == 1.0
    assert not PPOConfig().resolved(tank).horizon_terminal
    assert PPOConfig().resolved(tank).gamma == pytest.approx(0.99)
    assert not PPOConfig(horizon_terminal=False).resolved(room).horizon_terminal
    # a declared plant's agents keep their best validated policy; the shipped plants' their last
    assert DQNConfig().resolved(room).keep_best and PPOConfig().resolved(room).keep_best
    assert not DQNConfig().resolved(tank).keep_best
    assert not PPOConfig(keep_best=False).resolved(room).keep_best
    for env, ends in ((room, True), (tank, False)):
        rollout = env.rollout(env.max_steps, RandomPolicy(env, seed=0), break_when_any_done=False)
        assert rollout["next", "truncated"][:, -1].all()  # the env itself says: time limit
        agent = make_agent("dqn", env, DQNConfig(hidden=[8], buffer_size=1000, reward_scale=1.0))
        agent.remember(rollout)
        stored = agent.replay_buffer[:]["next", "terminated"].reshape(3, env.max_steps)
        assert bool(stored[:, -1].all()) is ends and not stored[:, :-1].any()
        assert not rollout["next", "terminated"].any()  # the collected batch is left as it was


def test_a_controller_with_returns_of_about_zero_caps_the_reward_factor():
    # A plant at rest at its setpoint: the PID's episodes cost nothing, and the factor is then
    # the cap times random actions' rather than unbounded.
    from hydra.core.config_store import ConfigStore

    from rl4eng.agents.normalize import CONTROLLER_FACTOR_CAP, calibrate

    class AtRest(PhysicsPlant):
        """An integrator that starts at its setpoint (a test of the reward factor's cap)."""

        name = "at_rest_probe"
        states = {"x": (-1.0, 1.0)}
        actions = {"u": (-1.0, 1.0)}
        measured = "x"
        starts = {"x": (0.0, 0.0)}
        dt, horizon, substeps, integrator = 1.0, 10, 1, "euler"
        pid_gains = (1.0, 0.0, 0.0)
        setpoint = 0.0

        def derivatives(self, s, a, p):
            return {"x": a["u"]}

        def reward(self, s, a, n, p):
            return -(n["x"] ** 2)

    register_plant(AtRest)
    try:
        env = make_env("at_rest_probe", batch_size=2)
        capped = calibrate(env, gamma=1.0, plants=64)
        PLANTS.pop("at_rest_probe")
        random = calibrate(env, gamma=1.0, plants=64)  # unregistered: random actions alone
    finally:
        PLANTS.pop("at_rest_probe", None)
        group = ConfigStore.instance().repo.get("env", {})
        for entry in ("at_rest_probe.yaml", "at_rest_probe_schema.yaml"):
            group.pop(entry, None)
    assert (capped.reward_source, random.reward_source) == ("controller", "random actions")
    assert capped.reward_scale == pytest.approx(CONTROLLER_FACTOR_CAP * random.reward_scale)


@pytest.mark.slow
def test_a_plant_of_two_actuators_gets_every_baseline_and_its_optimum(plants):
    plant, env = get_plant("vent_room"), make_env("vent_room")
    summary = evaluate(reference_policies(env), env, episodes=50).summary()
    assert {"pid", "pid_tuned", "mpc", "random", "optimal"} <= set(summary)
    for name in ("pid", "pid_tuned"):  # the PIDs drive the heater, the fan held off
        assert summary[name]["metrics"]["mean_fan"] == 0.0
    assert summary["optimal"]["metrics"]["mean_fan"] > 0.0  # it cools warm starts with the fan
    slack = plant.refinement(env).change
    for name, entry in summary.items():
        assert entry["return_mean"] <= summary["optimal"]["return_mean"] + slack, name
    assert summary["pid_tuned"]["return_mean"] >= summary["pid"]["return_mean"]


@pytest.mark.parametrize(
    "unit, mse, iae",
    [("°C", "MSE (°C²)", "IAE (°C·s)"), ("rad/s", "MSE ((rad/s)²)", "IAE ((rad/s)·s)")],
)
def test_the_error_metrics_square_the_whole_unit(unit, mse, iae):
    class Spinner(PhysicsPlant):
        """A first-order speed loop (a test of the metrics' headers)."""

        states = {"speed": (0.0, 10.0)}
        actions = {"torque": (0.0, 1.0)}
        units = {"speed": unit}
        measured = "speed"
        starts = {"speed": (0.0, 1.0)}
        dt, horizon, substeps, integrator = 1.0, 5, 1, "euler"
        setpoint = Param(5.0, "wanted speed")
        name = "spinner_probe"

        def derivatives(self, s, a, p):
            return {"speed": a["torque"] - 0.1 * s["speed"]}

        def reward(self, s, a, n, p):
            return -((n["speed"] - p.setpoint) ** 2)

    headers = {m.key: m.header for m in Spinner.metrics}
    assert (headers["mse"], headers["iae"]) == (mse, iae)


@pytest.mark.slow
def test_a_cooling_plant_gets_a_reverse_acting_pid_and_an_optimum_that_pre_cools(plants):
    """The office (``tests/plants/office.py``): more chiller lowers the temperature, so the tuned
    PID's gains are negative, as the author's; the optimum buys cold before the day tariff (8 h)
    for the occupied hours, where the PIDs only cool once the room is warm."""
    from rl4eng.plants.physics_baselines import reverse_acting, tuned_gains

    plant, env = get_plant("office"), make_env("office")
    assert reverse_acting(plant, env)
    kp, ki, _ = tuned_gains(plant, env, seed=0)
    assert kp <= 0 and ki <= 0 and (kp, ki) != (0.0, 0.0)
    result = evaluate(reference_policies(env), env, episodes=20, keep_trajectories=True)
    summary = result.summary()
    for name in ("pid", "pid_tuned", "mpc"):
        assert summary[name]["return_mean"] <= summary["optimal"]["return_mean"] + 1e-6, name
    assert summary["pid_tuned"]["return_mean"] > summary["pid"]["return_mean"]

    def before_eight(name):  # mean chiller power over 4 h to 8 h (steps 16-31)
        return float(result.results[name].trajectory["action"][:, 16:32].float().mean())

    assert before_eight("optimal") > 0.5 > before_eight("pid")


@pytest.mark.slow
def test_a_water_towers_optimum_fills_it_at_night_for_the_morning_peak(plants):
    """The water tower (``tests/plants/water_tower.py``): the town's peaks draw more than the
    pump gives, and a low level costs far more than pumping. The optimum pumps at the night
    price before 6 h and meets the morning peak from a fuller tower than the PIDs, whose worst
    level in it is lower; random actions cost many times the PID."""
    env = make_env("water_tower")
    result = evaluate(reference_policies(env), env, episodes=20, keep_trajectories=True)
    summary = result.summary()
    for name in ("pid", "pid_tuned", "mpc", "random"):
        assert summary[name]["return_mean"] <= summary["optimal"]["return_mean"] + 1e-6, name
    assert summary["random"]["return_mean"] < 5 * summary["pid"]["return_mean"]

    def level(name):  # (episodes, steps) level after each step
        return result.results[name].trajectory["next", "level"].float().reshape(20, -1)

    def pumped(name, steps):
        return float(result.results[name].trajectory["action"][:, steps].float().mean())

    night, peak = slice(0, 24), slice(28, 36)  # 0-6 h, 7-9 h
    assert pumped("optimal", night) > pumped("pid", night)
    assert float(level("optimal")[:, 27].mean()) > float(level("pid")[:, 27].mean())
    assert float(level("optimal")[:, peak].amin()) > float(level("pid")[:, peak].amin())


def test_a_plugin_plants_source_file_is_in_the_provenance_and_a_change_is_named(plants):
    """Two versions of a user's plant file give different numbers under one rl4eng commit: the
    file's SHA-256 is recorded, and the report's check names runs of one plant whose files
    differ (runs of two plants, or of a shipped plant, are not a difference)."""
    import hashlib

    from rl4eng.provenance import differences, provenance

    record = provenance(plant=get_plant("heated_room"))
    source = record["plant_source"]
    path = PLANT_DIR / "heated_room.py"
    assert source == {
        "module": "heated_room",
        "file": str(path.resolve()),
        "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
    }
    assert "plant_source" not in provenance(plant=get_plant("tank"))  # the commit records it
    other = provenance(plant=get_plant("two_tanks"))
    edited = {**record, "plant_source": {**source, "sha256": "f" * 64}}
    assert differences([record, other, provenance(plant=get_plant("tank"))]) == {}
    assert differences([record, edited]) == {
        "plant source (heated_room)": [
            f"heated_room.py {source['sha256'][:12]}",
            "heated_room.py ffffffffffff",
        ]
    }
