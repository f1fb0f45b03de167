"""Tests of the Gymnasium envs and of Stable-Baselines3's agents in the paired comparison.

The first tests (rl4eng without the extra) run everywhere. The rest need the ``sb3`` extra
(``pip install -e '.[sb3]'``, which CI installs) and are skipped without it.
"""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

import rl4eng  # noqa: F401  (registers the Gymnasium ids when gymnasium is installed)
from rl4eng.bench.sb3 import AGENTS, SB3Policy
from rl4eng.plants import BatteryEnv, TankLevelEnv, make_env

INSTALL_HINT = "pip install -e '.[sb3]'"


@pytest.fixture(scope="module")
def gymnasium():
    return pytest.importorskip(
        "gymnasium", reason=f"the Gymnasium API needs the sb3 extra: {INSTALL_HINT}"
    )


@pytest.fixture(scope="module")
def check_env(gymnasium):
    from gymnasium.utils.env_checker import check_env

    return check_env


@pytest.fixture(scope="module")
def sb3(gymnasium):
    return pytest.importorskip(
        "stable_baselines3", reason=f"the SB3 tests need the sb3 extra: {INSTALL_HINT}"
    )


def _python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )


# ------------------------------------------------------------------ without the extra
@pytest.mark.slow
def test_rl4eng_imports_without_gymnasium_and_the_gym_api_names_the_extra():
    # None in sys.modules makes `import gymnasium` fail, as if the extra were not installed.
    result = _python(
        "import sys\n"
        "sys.modules['gymnasium'] = None\n"
        "import rl4eng\n"
        "from rl4eng.plants import make_env\n"
        "make_env('tank').reset()\n"
        "try:\n"
        "    import rl4eng.gymnasium_env\n"
        "except ImportError as exc:\n"
        "    print('ImportError:', exc)\n"
    )
    assert result.returncode == 0, result.stderr
    assert "ImportError:" in result.stdout
    assert INSTALL_HINT in result.stdout


def test_import_rl4eng_stays_light():
    # Registration must not import torch: `import rl4eng` is used by light tools (reports).
    result = _python("import sys, rl4eng; print('torch' in sys.modules)")
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "False"


@pytest.mark.slow
def test_bench_sb3_without_the_extra_is_a_one_line_error():
    result = _python(
        "import sys\n"
        "sys.modules['stable_baselines3'] = None\n"
        "from rl4eng.bench.__main__ import main\n"
        "sys.exit(main(['sb3', '--timesteps', '8']))\n"
    )
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and INSTALL_HINT in lines[0], result.stderr


# ------------------------------------------------------------------ Gymnasium envs
ENV_CASES = [
    ("rl4eng/TankLevel-v0", {}),
    ("rl4eng/TankLevel-v0", {"action_mode": "discrete"}),
    ("rl4eng/Battery-v0", {}),
    ("rl4eng/GridWorld-v0", {}),
]
CASE_IDS = ["tank", "tank_discrete", "battery", "gridworld"]

# check_env's advice for any Box action not in [-1, 1] or [0, 1]; the tank's is the physical
# inflow range [0, max_inflow] m^3/s, as in the chapter.
ALLOWED_WARNING = "symmetric and normalized"


@pytest.mark.parametrize(("env_id", "params"), ENV_CASES, ids=CASE_IDS)
def test_registered_env_passes_check_env(gymnasium, check_env, env_id, params):
    env = gymnasium.make(env_id, **params)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=True)
    unexpected = [str(w.message) for w in caught if ALLOWED_WARNING not in str(w.message)]
    assert not unexpected
    assert isinstance(env.observation_space, gymnasium.spaces.Box)
    assert env.observation_space.dtype == np.float32
    assert np.isfinite(env.observation_space.low).all()
    assert np.isfinite(env.observation_space.high).all()


def test_spaces_follow_the_plant_and_keywords_reach_it(gymnasium):
    tank = gymnasium.make("rl4eng/TankLevel-v0", setpoint=6.0, max_inflow=3.0)
    assert tank.action_space == gymnasium.spaces.Box(0.0, 3.0, (1,), np.float32)
    obs, info = tank.reset(seed=0)
    assert obs.shape == (3,) and obs[2] == pytest.approx(6.0)
    assert info["setpoint"] == pytest.approx(6.0)
    assert tank.unwrapped.plant.setpoint == 6.0

    discrete = gymnasium.make("rl4eng/TankLevel-v0", setpoint=6.0, action_mode="discrete")
    assert discrete.action_space == gymnasium.spaces.Discrete(5)
    assert gymnasium.make("rl4eng/Battery-v0").action_space == gymnasium.spaces.Discrete(3)
    grid = gymnasium.make("rl4eng/GridWorld-v0", size=5)
    assert grid.action_space == gymnasium.spaces.Discrete(4)
    assert grid.observation_space.shape == (25,)


def test_bad_keywords_are_rejected_with_the_fix(gymnasium):
    with pytest.raises(ValueError, match="setpoint"):
        gymnasium.make("rl4eng/TankLevel-v0", setpoint=-1.0)
    with pytest.raises(TypeError, match="unexpected keyword"):
        gymnasium.make("rl4eng/TankLevel-v0", not_a_parameter=1)
    with pytest.raises(TypeError, match="reset\\(seed="):
        gymnasium.make("rl4eng/TankLevel-v0", seed=3)
    with pytest.raises(TypeError, match="make_vec"):
        gymnasium.make("rl4eng/TankLevel-v0", batch_size=4)


def test_gym_env_is_the_torchrl_env_at_batch_size_one(gymnasium):
    # Same start for the same seed, and the same rewards for the same actions: one physics.
    gym_env = gymnasium.make("rl4eng/TankLevel-v0", measurement_noise_std=0.1)
    torchrl_env = TankLevelEnv(batch_size=1, seed=7, measurement_noise_std=0.1)
    obs, _ = gym_env.reset(seed=7)
    td = torchrl_env.reset()
    np.testing.assert_array_equal(obs, td["observation"][0].numpy())
    rng = np.random.default_rng(0)
    for t in range(100):
        action = rng.uniform(0.0, 2.0, size=1).astype(np.float32)
        obs, reward, terminated, truncated, info = gym_env.step(action)
        td["action"] = torch.as_tensor(action).reshape(1, 1)
        nxt = torchrl_env.step(td)["next"]
        td = nxt.exclude("reward", "done", "terminated", "truncated")
        np.testing.assert_array_equal(obs, nxt["observation"][0].numpy())
        assert reward == pytest.approx(float(nxt["reward"]), abs=0)
        assert info["level"] == pytest.approx(float(nxt["level"]), abs=0)
        assert not terminated
        assert truncated == (t == 99)


def test_episode_ends_map_to_terminated_and_truncated(gymnasium):
    battery = gymnasium.make("rl4eng/Battery-v0")
    battery.reset(seed=0)
    flags = [battery.step(1)[2:4] for _ in range(24)]
    assert flags[-1] == (True, False)  # the end of the day is terminal
    assert all(f == (False, False) for f in flags[:-1])

    grid = gymnasium.make("rl4eng/GridWorld-v0", max_steps=5)
    grid.reset(seed=0)
    flags = [grid.step(2)[2:4] for _ in range(5)]  # walk into the bottom wall
    assert flags[-1] == (False, True)  # the step cap truncates
    right_up = [1, 1, 1, 0, 0, 0]
    grid = gymnasium.make("rl4eng/GridWorld-v0")
    grid.reset(seed=0)
    for action in right_up:
        _, reward, terminated, truncated, info = grid.step(action)
    assert terminated and not truncated and reward == 10.0
    assert list(info["position"]) == [3, 3]


def test_reset_seed_is_reproducible_and_unseeded_envs_differ(gymnasium):
    env = gymnasium.make("rl4eng/Battery-v0")
    first = env.reset(seed=11)[0]
    env.reset(seed=12)
    np.testing.assert_array_equal(env.reset(seed=11)[0], first)
    starts = {float(gymnasium.make("rl4eng/Battery-v0").reset()[0][3]) for _ in range(4)}
    assert len(starts) > 1


def test_invalid_actions_are_rejected(gymnasium):
    grid = gymnasium.make("rl4eng/GridWorld-v0")
    grid.reset(seed=0)
    with pytest.raises(ValueError, match="out of range"):
        grid.step(4)
    tank = gymnasium.make("rl4eng/TankLevel-v0", disable_env_checker=True)
    tank.reset(seed=0)
    with pytest.raises(ValueError, match="NaN"):
        tank.step(np.array([np.nan], dtype=np.float32))


def test_wraps_an_env_instance_with_its_parameters(check_env):
    from rl4eng.gymnasium_env import EngineeringGymEnv

    env = EngineeringGymEnv(BatteryEnv(capacity=13.5, batch_size=8))
    assert env.plant.batch_size == torch.Size([1])
    assert env.plant.capacity == 13.5
    check_env(env, skip_render_check=True)


# ------------------------------------------------------------------ Stable-Baselines3
TINY = {
    "PPO": {"n_steps": 128, "batch_size": 64, "n_epochs": 2},
    "DQN": {"learning_starts": 64, "buffer_size": 1_000, "train_freq": 4, "batch_size": 32},
}
TRAIN_CASES = [
    ("rl4eng/TankLevel-v0", {}, "PPO"),
    ("rl4eng/TankLevel-v0", {"action_mode": "discrete"}, "DQN"),
    ("rl4eng/Battery-v0", {}, "DQN"),
    ("rl4eng/GridWorld-v0", {}, "PPO"),
]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("env_id", "params", "algo"),
    TRAIN_CASES,
    ids=["tank_ppo", "tank_discrete_dqn", "battery_dqn", "gridworld_ppo"],
)
def test_tiny_sb3_training_through_gymnasium(gymnasium, sb3, env_id, params, algo):
    env = gymnasium.make(env_id, **params)
    model = getattr(sb3, algo)("MlpPolicy", env, seed=0, device="cpu", **TINY[algo])
    model.learn(total_timesteps=256)
    assert model.num_timesteps >= 256
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(np.asarray(action, dtype=env.action_space.dtype))


def _batched_tensordict(env, shape):
    td = env.with_batch(int(np.prod(shape)), seed=3).reset()
    return TensorDict({"observation": td["observation"].reshape(*shape, -1)}, batch_size=shape)


@pytest.mark.parametrize(
    ("env_id", "plant", "algo"),
    [("rl4eng/TankLevel-v0", "tank", "PPO"), ("rl4eng/Battery-v0", "battery", "DQN")],
    ids=["tank_ppo", "battery_dqn"],
)
def test_sb3_policy_gives_model_predict_actions(gymnasium, sb3, env_id, plant, algo):
    plant = make_env(plant)
    model = getattr(sb3, algo)("MlpPolicy", gymnasium.make(env_id), seed=0, device="cpu")
    policy = SB3Policy(model)
    td = _batched_tensordict(plant, (2, 5))
    out = policy(td.clone())["action"]
    obs = td["observation"].reshape(10, -1).numpy()
    expected, _ = model.predict(obs, deterministic=True)
    if algo == "DQN":
        assert out.dtype == torch.int64 and out.shape == (2, 5)
        np.testing.assert_array_equal(out.reshape(-1).numpy(), expected)
    else:
        assert out.dtype == torch.float32 and out.shape == (2, 5, 1)
        np.testing.assert_allclose(out.reshape(-1, 1).numpy(), expected, rtol=0, atol=0)
    # One plant at a time gives the same actions as the batch.
    single = [model.predict(o, deterministic=True)[0] for o in obs]
    np.testing.assert_allclose(np.asarray(single).reshape(-1), out.reshape(-1).numpy(), atol=1e-6)


def test_sb3_seed_makes_training_reproducible(gymnasium, sb3):
    def train():
        model = sb3.DQN(
            "MlpPolicy", gymnasium.make("rl4eng/Battery-v0"), seed=5, device="cpu", **TINY["DQN"]
        )
        model.learn(total_timesteps=200)
        return SB3Policy(model)(_batched_tensordict(BatteryEnv(), (64,)))["action"]

    torch.testing.assert_close(train(), train())


def _read_results(out, name):
    path = out / name / "results.json"
    assert path.is_file(), sorted(p.name for p in out.iterdir())
    return json.loads(path.read_text())


def _check_results(results, algo, env, baselines):
    assert results["algo"] == algo and results["env"] == env and results["seed"] == 1
    assert set(results["policies"]) == {algo, *baselines, "optimal"}
    assert results["train"]["frames"] >= 256 and results["train"]["wall_s"] > 0
    assert results["train"]["fps"] > 0
    assert results["eval"]["seed"] == 1000
    assert results["policies"]["optimal"]["score"] == pytest.approx(1.0)
    assert results["policies"][algo]["score"] is not None
    assert results["history"] and "eval_score" in results["history"][-1]
    assert results["env_params"]["name"] == env


def test_bench_sb3_smoke_writes_results(sb3, tmp_path, capsys):
    from rl4eng.bench.__main__ import main

    argv = ["sb3", "--agents", "sb3_dqn", "--timesteps", "256", "--seeds", "1"]
    argv += ["--episodes", "20", "--no-plots", "--out", str(tmp_path)]
    assert main(argv) == 0
    results = _read_results(tmp_path, "battery_sb3_dqn_seed1")
    _check_results(results, "sb3_dqn", "battery", {"hold", "rule", "rule_tuned", "random"})
    assert results["eval"]["episodes"] == 20
    assert results["sb3"]["class"] == "DQN" and results["sb3"]["total_timesteps"] == 256
    printed = capsys.readouterr().out
    assert "| `sb3_dqn` |" in printed and "| `optimal` |" in printed
    # the table rl4eng.train prints: intervals and the plant's metrics
    assert "| policy | return (95% CI) | score (95% CI) | daily cost ($) |" in printed
    assert (tmp_path / "summary.md").is_file()
    # The saved model is SB3's own format and acts as the evaluated one did.
    model = sb3.DQN.load(tmp_path / "battery_sb3_dqn_seed1" / "model.zip", device="cpu")
    td = _batched_tensordict(BatteryEnv(), (16,))
    assert SB3Policy(model)(td)["action"].shape == (16,)


@pytest.mark.slow
def test_bench_sb3_both_agents_smoke(sb3, tmp_path):
    from rl4eng.bench.sb3 import main

    argv = ["--timesteps", "256", "--seeds", "1", "--episodes", "10", "--out", str(tmp_path)]
    assert main(argv + ["--eval-interval", "128"]) == 0
    tank = _read_results(tmp_path, "tank_sb3_ppo_seed1")
    _check_results(tank, "sb3_ppo", "tank", {"pid", "pid_tuned", "random"})
    assert tank["sb3"]["hyperparameters"] == AGENTS["sb3_ppo"].hyperparameters
    assert tank["plots"]  # the trajectory plots were written
    assert (tmp_path / "tank_sb3_ppo_seed1" / "learning_curve.png").is_file()
    battery = _read_results(tmp_path, "battery_sb3_dqn_seed1")
    _check_results(battery, "sb3_dqn", "battery", {"hold", "rule", "rule_tuned", "random"})


def test_bench_rejects_bad_options(capsys):
    from rl4eng.bench.sb3 import main

    with pytest.raises(SystemExit) as exc:
        main(["--timesteps", "0"])
    assert exc.value.code == 2
    assert "--timesteps=0 is invalid" in capsys.readouterr().err


def test_the_ids_import_rl4eng_registers_are_the_plants_declared_ones(gymnasium):
    from rl4eng.gym_ids import GYM_IDS
    from rl4eng.plants import PLANTS

    for plant in PLANTS.values():
        # the ids read from the declarations' source name no other id than a plant declares
        assert {i for i, n in GYM_IDS.items() if n == plant.name} == {plant.gym_id}, plant.name
        assert plant.gym_id in gymnasium.registry


def test_the_light_ids_are_read_from_the_declarations_not_a_list(tmp_path):
    from rl4eng.gym_ids import declared_gym_ids

    (tmp_path / "kettle").mkdir()
    (tmp_path / "kettle" / "__init__.py").write_text(
        "import torch\n\nclass KettlePlant(Plant):\n    name = 'kettle'\n"
        "    gym_id = 'rl4eng/Kettle-v0'\n\nclass Helper:\n    name = 'no id'\n"
    )
    assert declared_gym_ids(tmp_path) == {"rl4eng/Kettle-v0": "kettle"}  # parsed, never run
    source = (Path(rl4eng.__file__).parent / "__init__.py").read_text()
    assert "GridWorld-v0" not in source  # the package's own ids are not written out again


@pytest.mark.slow
def test_bench_training_leaves_nothing_in_the_temp_directory(sb3, tmp_path, monkeypatch):
    # SB3's default logger makes tempdir/SB3-<date> on every learn(); the bench gives its model a
    # logger of no outputs instead.
    import tempfile

    from rl4eng.bench.sb3 import train_agent

    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    model, train, _ = train_agent(AGENTS["sb3_dqn"], 0, timesteps=64)
    assert train["frames"] >= 64 and model.num_timesteps >= 64
    assert list(tmp_path.iterdir()) == []
