"""Tests of the tank over a range of conditions: the drawn plants, the observation, the tuner, the
per-plant optimum and the config of ``env=tank_varying``."""

from __future__ import annotations

import io

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

from rl4eng.plants import TankLevelEnv, TankVaryingEnv, make_env, plant_of
from rl4eng.plants.tank.estimator import OBSERVER_COVARIANCES
from rl4eng.plants.tank.mpc import TankMPC
from rl4eng.plants.tank.optimal import TankOptimal
from rl4eng.plants.tank.tuning import pid_returns, training_draws, tuned_pid
from rl4eng.plants.tank_varying import TRAINING_DISTRIBUTION

#: the training distribution without its noise (the trajectories are then comparable).
NOISE_FREE = {"measurement_noise_std_range": None, "inflow_disturbance_std_range": None}
#: every range switched off: the chapter's tank, under the varying tank's name.
FIXED = {
    "setpoint_range": None,
    "outlet_coefficient_range": None,
    "area_range": None,
    **NOISE_FREE,
    "setpoint_step_share": 0.0,
}


#: one torch thread per module (tests/conftest.py): the cores are shared.
pytestmark = pytest.mark.usefixtures("one_thread")


def drive(env, steps: int, seed: int = 3):
    """``steps`` random inflows from a reset; the stacked transitions and the actions."""
    gen = torch.Generator().manual_seed(seed)
    actions = env.max_inflow * torch.rand((steps, *env.batch_size, 1), generator=gen)
    td, out = env.reset(), []
    for action in actions:
        td["action"] = action
        td = env.step(td)
        out.append(td.clone())
        td = step_mdp(td)
    return torch.stack(out, dim=0), actions


# ------------------------------------------------------------------ the drawn plants
def test_each_plant_draws_its_quantities_within_the_ranges():
    env = TankVaryingEnv(batch_size=512, seed=0)
    td = env.reset()
    for name, (low, high) in env.ranges.items():
        drawn = getattr(env, f"drawn_{name}")
        assert drawn.min() >= low and drawn.max() <= high, name
        assert drawn.std() > 0.2 * (high - low) / 3.5, name  # spread over the range
    assert torch.equal(td["setpoint"][..., 0], env.drawn_setpoint)
    assert torch.equal(td["outlet_coefficient"][..., 0], env.drawn_outlet_coefficient)
    stepped = env.drawn_setpoint_step_at <= env.max_steps
    share = stepped.float().mean().item()
    assert abs(share - TRAINING_DISTRIBUTION["setpoint_step_share"]) < 0.07
    first, last = TRAINING_DISTRIBUTION["setpoint_step_window"]
    at = env.drawn_setpoint_step_at[stepped]
    assert at.min() >= first and at.max() <= last


def test_the_dynamics_use_each_plants_own_parameters():
    env = TankVaryingEnv(batch_size=64, seed=1, **NOISE_FREE)
    td = env.reset()
    level = td["level"][..., 0].clone()
    td["action"] = torch.full((64, 1), 1.0)
    after = env.step(td)["next", "level"][..., 0]
    expected = level + (1.0 - env.drawn_outlet_coefficient * level.sqrt()) / env.drawn_area * 0.5
    torch.testing.assert_close(after, expected.clamp(0.0, 10.0))


def test_a_partial_reset_redraws_only_the_reset_plants():
    env = TankVaryingEnv(batch_size=8, seed=2)
    td = env.reset()
    before = {k: getattr(env, k).clone() for k in env.plant_state_keys if k.startswith("drawn_")}
    mask = torch.zeros(8, 1, dtype=torch.bool)
    mask[::2] = True
    td["_reset"] = mask
    env.reset(td)
    m = mask[:, 0]
    for name, old in before.items():
        new = getattr(env, name)
        assert torch.equal(new[~m], old[~m]), name
        if name != "drawn_setpoint_step_at":  # most plants have no step: "never" twice
            assert not torch.equal(new[m], old[m]), name


def test_the_same_seed_draws_the_same_plants_and_the_plant_state_resumes_exactly():
    a, _ = drive(TankVaryingEnv(batch_size=6, seed=5), 30)
    b, _ = drive(TankVaryingEnv(batch_size=6, seed=5), 30)
    assert torch.equal(a["next", "observation"], b["next", "observation"])
    # A checkpoint mid-episode (the drawn plants, the history, the generator) goes on exactly,
    # through the next episode's draws too.
    env = TankVaryingEnv(batch_size=6, seed=9)
    drive(env, 10)
    state = env.get_plant_state()
    assert {"drawn_area", "drawn_setpoint_step_at", "measurement_history"} <= set(state)
    other = TankVaryingEnv(batch_size=6, seed=123)
    other.reset()
    other.set_plant_state(state)

    def go_on(e):
        td, out = TensorDict(e._observe(), batch_size=e.batch_size), []
        for t in range(100):
            td["action"] = torch.full((6, 1), 0.5 + 0.01 * t)
            td = e.step(td)
            out.append(td["next"].exclude("done", "terminated", "truncated", "reward").clone())
            td = step_mdp(td)
        e.reset()  # new plants: the generator's state was restored too
        out.append(TensorDict(e._observe(), batch_size=e.batch_size))
        return torch.stack(out)

    first, second = go_on(env), go_on(other)
    for key in first.keys(True, True):
        assert torch.equal(first[key], second[key]), key


def test_with_every_range_off_it_is_the_chapters_tank_step_by_step():
    fixed, actions = drive(TankVaryingEnv(batch_size=16, seed=4, history_length=0, **FIXED), 100)
    gen_actions = actions
    chapter = TankLevelEnv(batch_size=16, seed=4)
    td, out = chapter.reset(), []
    for action in gen_actions:
        td["action"] = action
        td = chapter.step(td)
        out.append(td.clone())
        td = step_mdp(td)
    chapter_run = torch.stack(out, dim=0)
    assert set(fixed.keys(True, True)) == set(chapter_run.keys(True, True))
    for key in chapter_run.keys(True, True):
        assert torch.equal(fixed[key], chapter_run[key]), key


# ------------------------------------------------------------------ the observation
def test_the_observation_holds_the_measurement_changes_and_inflows_but_no_hidden_parameter():
    env = TankVaryingEnv(batch_size=4, seed=6, history_length=3)
    assert env.observation_spec["observation"].shape[-1] == 3 + 2 * 3
    traj, actions = drive(env, 5)
    obs = traj["next", "observation"]  # (steps, batch, 9)
    measured = obs[..., 0]
    # changes since the measurements 1, 2, 3 steps back (the first one repeated at the start)
    torch.testing.assert_close(obs[4, :, 3], measured[4] - measured[3])
    torch.testing.assert_close(obs[4, :, 5], measured[4] - measured[1])
    # the inflows commanded, newest first
    torch.testing.assert_close(obs[4, :, 6:9], actions[[4, 3, 2], :, 0].T)
    torch.testing.assert_close(obs[1, :, 8], torch.zeros(4))  # no inflow before the start
    # nothing of the hidden plant: the outlet coefficient is not a column
    k = env.drawn_outlet_coefficient
    assert not any(torch.allclose(obs[-1, :, i], k) for i in range(obs.shape[-1]))


def test_the_oracle_observation_adds_the_hidden_parameters():
    env = TankVaryingEnv(batch_size=4, seed=6, oracle_observation=True)
    obs = env.reset()["observation"]
    assert obs.shape[-1] == 3 + 2 * env.history_length + 4
    torch.testing.assert_close(obs[:, -4], env.drawn_outlet_coefficient)
    torch.testing.assert_close(obs[:, -3], env.drawn_area)
    assert plant_of(env).observation_bounds(env) is None


def test_the_observer_is_the_mpcs_filter_run_on_the_measurements_and_commanded_inflows():
    # env.observer adds the offset-free MPC's estimate; it must be computable by a controller:
    # replayed from the measured level (column 0) and the commanded inflows alone, with the
    # MPC's own estimator, it gives the same three columns at every step.
    env = TankVaryingEnv(batch_size=8, seed=11, observer=True)
    assert env.n_observations == 3 + 2 * env.history_length + 3
    assert {"observer_state", "observer_covariance"} <= set(env.plant_state_keys)
    traj, actions = drive(env, 40)
    first = traj["observation"][0]  # the reset's observation
    measured = torch.cat([first[None, :, 0], traj["next", "observation"][..., 0]])  # (41, 8)
    setpoint = torch.cat([first[None, :, 2], traj["next", "observation"][..., 2]])
    mpc = TankMPC(env, **OBSERVER_COVARIANCES)
    start = torch.zeros(8, dtype=torch.bool)
    state, covariance = mpc.estimate(measured[0].double(), start | True, None, None, None)
    for t in range(41):
        if t:
            inflow = actions[t - 1, :, 0].double()
            state, covariance = mpc.estimate(measured[t].double(), start, state, covariance, inflow)
        obs = first if t == 0 else traj["next", "observation"][t - 1]
        level, disturbance = state[:, 0].float(), state[:, 1].float()
        torch.testing.assert_close(obs[:, -3], level - setpoint[t], atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(obs[:, -2], disturbance, atol=1e-4, rtol=1e-4)
        steady = 0.5 * setpoint[t].sqrt() - disturbance
        torch.testing.assert_close(obs[:, -1], steady, atol=1e-4, rtol=1e-4)
    # It estimates the model error: the extra inflow the nominal model (k = 0.5) misses, about
    # (0.5 - k) * sqrt(h) once settled, with the sign of the true outlet's error.
    assert (
        traj["next", "observation"][-1, :, -2].sign() == (0.5 - env.drawn_outlet_coefficient).sign()
    ).float().mean() >= 0.75


def test_the_observer_is_causal_and_restarts_with_each_episode():
    # What it shows at step t depends on nothing after t: other later actions change nothing
    # before them.
    env_a, env_b = (TankVaryingEnv(batch_size=4, seed=12, observer=True) for _ in range(2))
    td_a, td_b = env_a.reset(), env_b.reset()
    for t in range(30):
        td_a["action"] = torch.full((4, 1), 1.0)
        td_b["action"] = torch.full((4, 1), 1.0 if t < 20 else 0.2)
        td_a, td_b = env_a.step(td_a), env_b.step(td_b)
        same = torch.equal(td_a["next", "observation"], td_b["next", "observation"])
        assert same == (t < 20), t
        td_a, td_b = step_mdp(td_a), step_mdp(td_b)
    # A partial reset restarts the estimate of the reset plants only (no disturbance yet).
    before = env_a.observer_state.clone()
    mask = torch.tensor([True, False, True, False])
    reset = env_a.reset(TensorDict({"_reset": mask.unsqueeze(-1)}, batch_size=[4]))
    torch.testing.assert_close(env_a.observer_state[~mask], before[~mask])
    assert torch.equal(env_a.observer_state[mask, 1], torch.zeros(2))
    torch.testing.assert_close(reset["observation"][mask, -2], torch.zeros(2))


def test_a_setpoint_step_happens_at_its_drawn_step():
    env = TankVaryingEnv(batch_size=32, seed=8, setpoint_step_share=1.0, **NOISE_FREE)
    traj, _ = drive(env, 100)
    setpoints = traj["setpoint"][..., 0]  # the setpoint in force while step t is taken
    t = torch.arange(100).unsqueeze(-1)
    expected = torch.where(t >= env.drawn_setpoint_step_at, env.drawn_setpoint_after_step, 0.0)
    expected = torch.where(t >= env.drawn_setpoint_step_at, expected, env.drawn_setpoint)
    assert torch.equal(setpoints, expected)


@pytest.mark.parametrize(
    ("params", "named"),
    [
        ({"setpoint_range": [8.0, 2.0]}, "setpoint_range"),
        ({"area_range": [0.0, 1.0]}, "area_range"),
        ({"measurement_noise_std_range": [-0.1, 0.1]}, "measurement_noise_std_range"),
        ({"setpoint_step_share": 1.5}, "setpoint_step_share"),
        ({"setpoint_step_window": [0, 50]}, "setpoint_step_window"),
        ({"history_length": -1}, "history_length"),
        ({"setpoint_steps": [[50, 6.0]]}, "setpoint_steps"),
        ({"setpoint_range": None}, "setpoint_step_share"),
    ],
)
def test_bad_distribution_parameters_raise_naming_them(params, named):
    with pytest.raises(ValueError, match=named):
        TankVaryingEnv(**params)


def test_env_tank_varying_composes_with_overridable_bounds():
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from rl4eng.cli import CONF_DIR
    from rl4eng.config import register_configs
    from rl4eng.plants import build_env

    register_configs()
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            cfg = compose(
                "evaluate", ["env=tank_varying", "env.setpoint_range=[3,7]", "env.area_range=null"]
            )
    finally:
        GlobalHydra.instance().clear()
    env = build_env(cfg.env, batch_size=4)
    assert env.name == "tank_varying" and env.ranges["setpoint"] == (3.0, 7.0)
    assert "area" not in env.ranges
    assert cfg.env.outlet_coefficient_range == [0.35, 0.65]  # the training distribution


# ------------------------------------------------------------------ baselines and optimum
def test_the_tuner_simulates_the_drawn_plants_as_the_env_does():
    env = TankVaryingEnv(**NOISE_FREE)
    policy = tuned_pid(env, tune_seed=77)
    draws = training_draws(env, 16, 77)
    rolled = env.with_batch(16, seed=77).rollout(100, policy)
    torch.testing.assert_close(rolled["level"][:, 0, 0], draws.starts)
    env_returns = rolled["next", "reward"].sum((-2, -1)).double()
    gains = [torch.tensor([g]) for g in (policy.kp, policy.ki, policy.kd)]
    simulated = pid_returns(env, draws.starts, *gains, draws=draws)[0]
    torch.testing.assert_close(simulated, env_returns, atol=1e-3, rtol=0)


def test_noise_aware_tuning_beats_gains_tuned_without_the_noise():
    noisy = TankLevelEnv(measurement_noise_std=0.1)
    aware = tuned_pid(noisy, tune_seed=5)
    unaware = tuned_pid(noisy, tune_seed=5, tuned_on=TankLevelEnv())
    draws = training_draws(noisy, 64, 999)  # other plants and noise than the tuning's
    gains = {p: [torch.tensor([g]) for g in (p.kp, p.ki, p.kd)] for p in (aware, unaware)}
    mean = {p: pid_returns(noisy, draws.starts, *g, draws=draws).mean() for p, g in gains.items()}
    assert mean[aware] > mean[unaware] + 0.5


def _rollout_return(env, policy, td) -> torch.Tensor:
    total = torch.zeros(env.batch_size, dtype=torch.float64)
    for _ in range(env.max_steps):
        td = env.step(policy(td))
        total += td["next", "reward"][..., 0].double()
        td = step_mdp(td, keep_other=True)
    return total


def test_the_optimum_of_drawn_plants_is_each_plants_own_dp():
    env = TankVaryingEnv(batch_size=3, seed=11, **NOISE_FREE, setpoint_step_share=0.0)
    optimum = plant_of(env).optimum(env)
    td = env.reset()
    starts = td["level"][..., 0].clone()
    plants = [
        {
            "setpoint": float(env.drawn_setpoint[i]),
            "outlet_coefficient": float(env.drawn_outlet_coefficient[i]),
            "area": float(env.drawn_area[i]),
        }
        for i in range(3)
    ]
    returns = _rollout_return(env, optimum, td)
    assert optimum.per_plant and optimum.solves == 1  # once for the 3 plants, then reused
    for i, params in enumerate(plants):
        one = TankLevelEnv(**params)
        one.reset()
        one.level = starts[i : i + 1].clone()
        one.measured_level = one.level.clone()
        td1 = TensorDict(one._observe(), batch_size=[1])
        exact = _rollout_return(one, TankOptimal(one), td1)
        # coarser grids for drawn plants (201 levels, 21 inflows): the same return to 5e-4
        assert returns[i].item() == pytest.approx(exact.item(), rel=5e-4)


def test_the_distributions_optimum_is_labelled_an_oracle():
    env = make_env("tank_varying")
    plant = plant_of(env)
    assert not plant.optimum_is_exact(env)
    assert plant.optimum_label(env).startswith("optimal (oracle")
    assert "oracle" in plant.optimum_note(env)
    fixed = make_env("tank_varying", **FIXED)
    assert plant.optimum_is_exact(fixed) and plant.optimum_label(fixed) == "optimal"


# ------------------------------------------------------------------ the agents' observation scale
def test_dqn_scales_its_observation_only_when_asked():
    from rl4eng.agents import make_agent
    from rl4eng.agents.dqn import DQNConfig

    env = TankVaryingEnv(batch_size=4, seed=13, action_mode="discrete")
    # Off with obs_norm=false (the shipped plants' files): no scaling layer, the chapter plants'
    # networks (and checkpoints) unchanged; by default the calibrated norm instead.
    plain = make_agent("dqn", env, DQNConfig(obs_norm=False, reward_scale=1.0))
    assert not any("scale" in key for key in plain.state_dict())
    assert any(".norm." in key for key in make_agent("dqn", env, DQNConfig()).state_dict())
    n = env.n_observations
    scale = [0.5 + 0.1 * i for i in range(n)]
    scaled = make_agent("dqn", env, DQNConfig(obs_scale=scale))
    td = env.reset()
    with torch.no_grad():
        values = scaled.eval_policy(td.clone())["action_value"]
        network = scaled.eval_policy.module[0].module[1]  # the MLP after the scale
        expected = network(td["observation"] * torch.tensor(scale))
    torch.testing.assert_close(values, expected)


@pytest.mark.parametrize("algo", ["ppo", "dqn"])
def test_an_observation_scale_of_the_wrong_length_is_a_config_error(algo):
    from rl4eng.agents import AGENTS, make_agent
    from rl4eng.errors import ConfigError

    env = TankVaryingEnv(batch_size=2, seed=0, observer=True, action_mode="discrete")
    n = env.n_observations
    with pytest.raises(
        ConfigError,
        match=f"algo.obs_scale has 3 entries but env=tank_varying observes {n}: give {n} factors",
    ):
        make_agent(algo, env, AGENTS[algo][1](obs_scale=[1.0, 2.0, 3.0]))


# ------------------------------------------------------------------ PPO's feedforward actor
def _free_feedback():
    from rl4eng.agents.ppo import PPOConfig

    return PPOConfig(model="feedforward", model_kwargs={"feedback": "free"})


def test_the_tank_says_where_its_steady_state_inflow_is_only_with_the_observer():
    env = TankVaryingEnv(batch_size=3, seed=2, observer=True)
    index = env.steady_state_action_index
    td = env.reset()
    level, disturbance = env.observer_state.unbind(-1)
    steady = env.filter.steady_inflow(disturbance, td["setpoint"].squeeze(-1))
    torch.testing.assert_close(td["observation"][..., index], steady)
    assert TankVaryingEnv(batch_size=3, seed=2).steady_state_action_index is None
    discrete = TankVaryingEnv(batch_size=3, seed=2, observer=True, action_mode="discrete")
    assert discrete.steady_state_action_index is None


def test_ppos_feedforward_actor_acts_the_feedforward_when_its_feedback_is_zero():
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from rl4eng.agents import make_agent
    from rl4eng.agents.ppo import PPOConfig

    env = TankVaryingEnv(batch_size=6, seed=5, observer=True)
    plain = make_agent("ppo", env, PPOConfig())
    assert not any("low" in key for key in plain.state_dict())  # off: the network unchanged
    agent = make_agent("ppo", env, _free_feedback())
    network = agent.eval_policy.module[0].module.params[0][1]  # the MLP after the scale
    with torch.no_grad():
        network[-1].weight.zero_()
        network[-1].bias.zero_()
    td = env.reset()
    index = env.steady_state_action_index
    # feedforwards inside the bounds [0, max_inflow] and beyond them on both sides
    feedforward = torch.tensor([-0.3, 0.0, 0.25, 0.9, 1.7, 2.6]) * env.max_inflow / 2.0
    td["observation"][:, index] = feedforward
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        action = agent.eval_policy(td.clone())["action"].squeeze(-1)
    expected = feedforward.clamp(0.0, env.max_inflow)
    torch.testing.assert_close(action, expected, atol=2e-4 * env.max_inflow, rtol=0.0)
    # ... and the network's output moves the action (a feedback, not a constant).
    with torch.no_grad():
        network[-1].bias[0] = 0.5
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        moved = agent.eval_policy(td.clone())["action"].squeeze(-1)
    assert (moved[2:4] > action[2:4] + 1e-3).all()


@pytest.mark.parametrize(
    "env_kwargs",
    [{}, {"observer": True, "action_mode": "discrete"}],
    ids=["no-observer", "discrete"],
)
def test_ppos_feedforward_without_a_steady_state_feature_is_a_config_error(env_kwargs):
    from rl4eng.agents import make_agent
    from rl4eng.agents.ppo import PPOConfig
    from rl4eng.errors import ConfigError

    env = TankVaryingEnv(batch_size=2, seed=0, **env_kwargs)
    with pytest.raises(ConfigError, match="algo.model=feedforward needs an env that observes"):
        make_agent("ppo", env, PPOConfig(model="feedforward"))


def test_ppos_error_gain_feedback_acts_the_feedforward_at_the_setpoint_whatever_its_weights():
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from rl4eng.agents import make_agent
    from rl4eng.agents.ppo import PPOConfig

    env = TankVaryingEnv(batch_size=5, seed=4, observer=True)
    td = env.reset()
    error = env.tracking_error_index
    level, _ = env.observer_state.unbind(-1)
    torch.testing.assert_close(td["observation"][..., error], level - td["setpoint"][..., 0])
    cfg = PPOConfig(model="feedforward", model_kwargs={"feedback": "error_gain"})
    torch.manual_seed(0)  # untrained weights of their own, whatever the tests before drew
    agent = make_agent("ppo", env, cfg)
    feedforward = torch.tensor([0.2, 0.7, 1.0, 1.3, 1.8])
    td["observation"][:, env.steady_state_action_index] = feedforward
    td["observation"][:, error] = 0.0  # at the setpoint: no feedback, the untrained weights
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        action = agent.eval_policy(td.clone())["action"].squeeze(-1)
        torch.testing.assert_close(action, feedforward)
        td["observation"][:, error] = 0.5  # off it: the learnt gain acts
        moved = agent.eval_policy(td.clone())["action"].squeeze(-1)
    assert (moved - feedforward).abs().min() > 1e-4
    assert TankVaryingEnv(batch_size=2, seed=0).tracking_error_index is None


def test_ppos_gain_feedback_needs_an_observed_tracking_error_and_a_known_feedback(monkeypatch):
    from rl4eng.agents import make_agent
    from rl4eng.agents.ppo import PPOConfig
    from rl4eng.errors import ConfigError

    with pytest.raises(ConfigError, match="feedback='integral' is invalid: it must be one of"):
        PPOConfig(model="feedforward", model_kwargs={"feedback": "integral"})
    # an env that observes its steady-state action but not its tracking error
    monkeypatch.setattr(TankVaryingEnv, "tracking_error_index", property(lambda self: None))
    env = TankVaryingEnv(batch_size=2, seed=0, observer=True)
    with pytest.raises(ConfigError, match="feedback=error_gain needs an env that observes its"):
        make_agent(
            "ppo", env, PPOConfig(model="feedforward", model_kwargs={"feedback": "error_gain"})
        )
    make_agent("ppo", env, _free_feedback())  # the free feedback needs no error


def test_ppos_corrective_gain_acts_against_the_error_whatever_its_weights():
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from rl4eng.agents import make_agent
    from rl4eng.agents.ppo import PPOConfig

    env = TankVaryingEnv(batch_size=6, seed=4, observer=True)
    td = env.reset()
    error = env.tracking_error_index
    cfg = PPOConfig(model="feedforward", model_kwargs={"feedback": "corrective_gain"})
    torch.manual_seed(3)
    agent = make_agent("ppo", env, cfg)
    with torch.no_grad():  # large random weights: a free gain would take either sign
        for parameter in agent.eval_policy.parameters():
            parameter.normal_(0.0, 3.0)
    td["observation"][:, env.steady_state_action_index] = 1.0  # mid-range feedforward
    errors = torch.tensor([-4.0, -1.0, -0.1, 0.1, 1.0, 4.0])
    td["observation"][:, error] = errors
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        action = agent.eval_policy(td.clone())["action"].squeeze(-1)
        td["observation"][:, error] = 0.0
        at_setpoint = agent.eval_policy(td.clone())["action"].squeeze(-1)
    assert (action[errors < 0] >= 1.0).all() and (action[errors > 0] <= 1.0).all()
    torch.testing.assert_close(at_setpoint, torch.ones(6))


def test_ppos_reward_scale_feeds_gae_a_scaled_copy_and_leaves_the_rewards_alone():
    from rl4eng.agents import make_agent
    from rl4eng.agents.ppo import PPOConfig

    env = TankVaryingEnv(batch_size=4, seed=6, observer=True)
    cfg = PPOConfig(reward_scale=0.1, epochs=1, minibatch_size=8, total_frames=16)
    agent = make_agent("ppo", env, cfg)
    assert agent.advantage.tensor_keys.reward == "scaled_reward"
    with torch.no_grad():
        batch = env.rollout(4, agent.collection_policy)
    reward = batch["next", "reward"].clone()
    agent.update(batch, 16)
    assert torch.equal(batch["next", "reward"], reward)  # what the trainer's returns read
    torch.testing.assert_close(batch["next", "scaled_reward"], 0.1 * reward)
    unscaled = make_agent("ppo", env, PPOConfig(reward_scale=1.0))
    assert unscaled.advantage.tensor_keys.reward == "reward"


def test_ppos_feedforward_agent_restored_from_its_state_learns_exactly_as_the_original():
    from rl4eng.agents import make_agent
    from rl4eng.agents.ppo import PPOConfig

    env = TankVaryingEnv(batch_size=4, seed=9, observer=True)
    cfg = PPOConfig(
        model="feedforward", model_kwargs={"feedback": "error_gain"}, epochs=2, minibatch_size=8
    )
    torch.manual_seed(0)
    original = make_agent("ppo", env, cfg)
    with torch.no_grad():
        first = env.rollout(4, original.collection_policy)
    original.update(first, 16)
    torch.manual_seed(1)  # other initial weights: everything must come from the state
    restored = make_agent("ppo", env, cfg)
    saved = io.BytesIO()  # through bytes, as a checkpoint: no tensor shared with the original
    torch.save({"agent": original.state_dict(), "extra": original.extra_state()}, saved)
    saved.seek(0)
    payload = torch.load(saved, weights_only=True)
    restored.load_state_dict(payload["agent"])
    restored.load_extra_state(payload["extra"])
    with torch.no_grad():
        batch = env.rollout(4, original.collection_policy)
    original.update(batch.clone(), 32)
    restored.update(batch.clone(), 32)
    learnt = restored.state_dict()
    for name, value in original.state_dict().items():
        assert torch.equal(value, learnt[name]), name
