"""Tests of training: every env x algo end to end, learning, determinism, configs, errors, checkpoints.

Most runs are in-process (``rl4eng.train.run`` on a config composed with Hydra's compose API) with
tiny budgets, and the bad overrides go through ``rl4eng.train.main()`` in-process (they stop in
the pre-flight check). One end-to-end run and one error caught inside the job go through
``python -m rl4eng.train`` in a subprocess, run from a temporary folder.
"""

from __future__ import annotations

import contextlib
import functools
import io
import json
import math
from pathlib import Path

import pytest
import torch
import yaml
from conftest import assert_one_line_error
from helpers import run_cli
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import OmegaConf

from rl4eng import train as train_cli
from rl4eng.agents import AGENTS, fits
from rl4eng.cli import CONF_DIR
from rl4eng.config import register_configs
from rl4eng.evaluate import evaluate_checkpoint
from rl4eng.plants import PLANTS, make_env
from rl4eng.run.checkpoint import CHECKPOINT_NAME

#: the smoke budget: a few batches of training, a small final evaluation, no plots.
TINY = [
    "algo.total_frames=2000",
    "algo.num_envs=8",
    "eval.episodes=20",
    "periodic_eval_episodes=5",
    "eval.plots=false",
    "progress=false",
]


@functools.cache
def baselines(env: str) -> list[str]:
    """The table's rows before the agent: the plant's baselines as it names them, the optimum
    (tests/test_baselines.py checks the names each plant gives)."""
    return [*PLANTS[env].baseline_names(make_env(env)), "optimal"]


PAIRS = [(env, algo) for env in PLANTS for algo in AGENTS if fits(algo, env)]


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """``run`` sets torch's thread count (``threads=1``); put the caller's back afterwards."""
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def compose_cfg(overrides: list[str], config_name: str = "config"):
    """Compose ``conf/<config_name>.yaml`` with ``overrides``, as the command line would."""
    register_configs()
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            return compose(config_name=config_name, overrides=overrides)
    finally:
        GlobalHydra.instance().clear()


def train(out_dir: Path, overrides: list[str]) -> dict:
    return train_cli.run(compose_cfg(overrides), out_dir)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """(env, algo, seed) -> (results, run folder) of a tiny in-process run, each trained once."""
    cache: dict[tuple[str, str, int], tuple[dict, Path]] = {}

    def get(env: str, algo: str, seed: int = 0) -> tuple[dict, Path]:
        key = (env, algo, seed)
        if key not in cache:
            out = tmp_path_factory.mktemp(f"{env}_{algo}_seed{seed}")
            results = train(out, [f"env={env}", f"algo={algo}", f"seed={seed}", *TINY])
            cache[key] = (results, out)
        return cache[key]

    return get


# ------------------------------------------------------------------ smoke: every env x algo
@pytest.mark.slow
@pytest.mark.parametrize(("env", "algo"), PAIRS, ids=[f"{e}-{a}" for e, a in PAIRS])
def test_every_pair_trains_and_writes_complete_results(runs, env, algo):
    results, out = runs(env, algo)
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk["policies"][algo]["returns"] == results["policies"][algo]["returns"]
    assert on_disk["env"] == env and on_disk["algo"] == algo and on_disk["seed"] == 0
    assert list(on_disk["policies"]) == [*baselines(env), algo]
    assert on_disk["eval"] == {"episodes": 20, "seed": 1000}
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    per_batch = cfg["algo"]["num_envs"] * cfg["algo"]["steps_per_batch"]
    frames = on_disk["train"]["frames"]
    assert 2000 <= frames < 2000 + per_batch and frames % per_batch == 0
    wall_s = on_disk["train"]["wall_s"]  # filled in (its value is a timing: not checked)
    assert isinstance(wall_s, float) and math.isfinite(wall_s) and wall_s >= 0
    assert on_disk["history"] and on_disk["history"][-1]["frames"] == frames
    agent = on_disk["policies"][algo]
    assert len(agent["returns"]) == 20
    assert isinstance(agent["score"], float) and isinstance(agent["return_mean"], float)
    assert agent["metrics"]  # the env's engineering metrics, for the agent too
    assert set(on_disk["policies"]["optimal"]["metrics"]) == set(agent["metrics"])
    for name in ("comparison.md", "config.yaml", CHECKPOINT_NAME):
        assert (out / name).is_file(), name
    assert f"`{algo}`" in (out / "comparison.md").read_text()
    assert cfg["algo"]["name"] == algo and cfg["env"]["name"] == env and cfg["seed"] == 0
    if env in ("tank", "tank_varying"):
        # DQN and Q-learning need discrete actions: the chapter's five flow rates
        mode = "continuous" if algo == "ppo" else "discrete"
        assert cfg["env"]["action_mode"] == on_disk["env_params"]["action_mode"] == mode


@pytest.mark.slow
def test_command_end_to_end_writes_every_file(tmp_path):
    out = tmp_path / "run"
    args = ["env=gridworld", "algo=qlearning", *[a for a in TINY if a != "eval.plots=false"]]
    proc = run_cli(["-m", "rl4eng.train", *args, f"hydra.run.dir={out}"], tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads((out / "results.json").read_text())
    assert results["algo"] == "qlearning" and results["env"] == "gridworld"
    for name in ("learning_curve.png", "comparison.md", "config.yaml", CHECKPOINT_NAME):
        assert (out / name).is_file(), name
    assert (out / "learning_curve.png").read_bytes()[:4] == b"\x89PNG"
    for plot in results["plots"]:
        assert (out / plot).read_bytes()[:4] == b"\x89PNG", plot
    logs = {p.relative_to(out / "logs" / "scalars").as_posix() for p in out.rglob("*.csv")}
    assert {"eval/return.csv", "train/td_error.csv", "final/score.csv"} <= logs
    rows = (out / "logs" / "scalars" / "eval" / "return.csv").read_text().splitlines()
    assert rows[0] == "frames,value" and rows[1].startswith("0,")  # a header; frame 0 first
    assert results["history"][0]["frames"] == 0  # the untrained agent starts the curve
    # train.log holds what the run printed (and no TorchRL INFO line reaches the console)
    log = (out / "train.log").read_text()
    assert "| `qlearning` |" in log and f"run folder: {out}" in log and "trained " in log
    assert "[torchrl][INFO]" not in proc.stdout + proc.stderr
    # what made the numbers
    made = results["provenance"]
    assert made["versions"]["torch"] == torch.__version__ and made["threads"] == 1
    assert made["command"].startswith("python -m rl4eng.train env=gridworld")
    assert made["commit"] is None or len(made["commit"]) == 40
    assert not list(tmp_path.glob("outputs"))  # nothing written outside the run folder
    assert yaml.safe_load((out / "config.yaml").read_text())["env"]["name"] == "gridworld"


# ------------------------------------------------------------------ learning
LEARN = ["eval.episodes=50", "periodic_eval_episodes=5", "eval.plots=false", "progress=false"]


def test_qlearning_reaches_the_optimum_on_the_grid_world(tmp_path):
    # the pair's defaults (conf/env_algo/gridworld_qlearning.yaml) with a fifth of the budget
    results = train(tmp_path, ["env=gridworld", "algo=qlearning", "algo.total_frames=4000", *LEARN])
    agent = results["policies"]["qlearning"]
    assert agent["metrics"]["success"] == 1.0 and agent["metrics"]["pit"] == 0.0
    assert agent["returns"] == pytest.approx([9.5] * 50)
    assert agent["score"] == pytest.approx(1.0)


@pytest.mark.slow
def test_dqn_beats_holding_on_the_battery(tmp_path):
    small = [
        "algo.total_frames=10240",
        "algo.num_envs=32",
        "algo.steps_per_batch=4",
        "algo.learning_starts=512",
        "algo.epsilon_decay_frames=5000",
        "algo.updates_per_batch=2",
        "algo.batch_size=128",
        "algo.eval_interval=0",
    ]
    results = train(tmp_path, ["env=battery", "algo=dqn", *small, *LEARN])
    policies = results["policies"]
    hold = policies["hold"]["metrics"]["daily_cost"]
    dqn = policies["dqn"]["metrics"]["daily_cost"]
    assert dqn < hold - 0.05  # saves at least 5 cents a day (the optimum saves about 30)
    assert policies["dqn"]["metrics"]["savings_vs_hold"] > 0.05
    assert policies["dqn"]["score"] > 0.25
    assert policies["dqn"]["return_ci95"][0] > policies["hold"]["return_mean"]


# ------------------------------------------------------------------ determinism
def _weights(run_dir: Path) -> dict[str, torch.Tensor]:
    return torch.load(run_dir / CHECKPOINT_NAME, weights_only=True)["agent"]


@pytest.mark.slow
@pytest.mark.parametrize(("env", "algo"), [("battery", "dqn"), ("battery", "ppo")])
def test_same_seed_same_numbers_other_seed_other_numbers(runs, tmp_path, env, algo):
    first, first_dir = runs(env, algo, seed=0)
    again = train(tmp_path, [f"env={env}", f"algo={algo}", "seed=0", *TINY])
    other, other_dir = runs(env, algo, seed=1)
    assert again["policies"][algo]["returns"] == first["policies"][algo]["returns"]
    assert again["history"] == first["history"]
    assert again["train"]["frames"] == first["train"]["frames"]
    same, changed = _weights(first_dir), _weights(tmp_path)
    assert all(torch.equal(same[k], changed[k]) for k in same)
    # another seed: other initial weights, exploration and training starts
    other_weights = _weights(other_dir)
    assert any(not torch.equal(same[k], other_weights[k]) for k in same)
    if algo == "dqn":
        assert other["policies"][algo]["returns"] != first["policies"][algo]["returns"]
    # (PPO's greedy policy after 2000 frames on the battery is the same for seeds 0, 1, 2)
    # the baselines do not depend on the training seed: they are paired with the agent
    for name in baselines(env):
        assert other["policies"][name]["returns"] == first["policies"][name]["returns"]


# ------------------------------------------------------------------ configs
def _yamls(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF_DIR / group).glob("*.yaml"))


@pytest.mark.parametrize(
    ("group", "choice"),
    [(g, c) for g in ("env", "algo", "logger") for c in _yamls(g)],
)
def test_every_group_choice_composes(group, choice):
    cfg = compose_cfg([f"{group}={choice}"])
    node = cfg[group]
    if group == "logger":
        assert node.backend == choice
    else:
        assert node.name == choice
    train_cli.validate(cfg)


@pytest.mark.parametrize("pair", _yamls("env_algo"))
def test_every_env_algo_file_composes_and_applies(pair):
    # <env>_<algo> (chosen by env= and algo=) or <env>_<algo>_<variant> (chosen by env_algo=)
    found = [
        (env, algo)
        for env in PLANTS
        for algo in AGENTS
        if pair == f"{env}_{algo}" or pair.startswith(f"{env}_{algo}_")
    ]
    assert len(found) == 1, f"{pair}.yaml names no single env and algo"
    (env, algo), variant = found[0], pair != "_".join(found[0])
    if variant:  # a variant replaces the pair's file
        assert (CONF_DIR / "env_algo" / f"{env}_{algo}.yaml").exists()
    cfg = compose_cfg([f"env={env}", f"algo={algo}", *([f"env_algo={pair}"] if variant else [])])
    train_cli.validate(cfg)
    settings = OmegaConf.load(CONF_DIR / "env_algo" / f"{pair}.yaml")
    for group in ("env", "algo"):
        for key, value in (settings.get(group) or {}).items():
            assert cfg[group][key] == value, f"{group}.{key}"


@pytest.mark.parametrize("env", list(PLANTS))
def test_evaluate_config_composes_for_every_env(env):
    cfg = compose_cfg([f"env={env}"], config_name="evaluate")
    assert cfg.env.name == env and cfg.checkpoint is None


#: the tank without its pair file (conf/env_algo/tank_<algo>.yaml sets action_mode: discrete).
SWITCHED = ["env=tank", "~env_algo", *[a for a in TINY if not a.startswith("algo.total")]]


@pytest.fixture(scope="module")
def switched(tmp_path_factory):
    """algo -> (results, run folder, stdout) of a tiny tank run composed without the pair file."""
    cache: dict[str, tuple[dict, Path, str]] = {}

    def get(algo: str) -> tuple[dict, Path, str]:
        if algo not in cache:
            out = tmp_path_factory.mktemp(f"tank_{algo}_switched")
            cfg = compose_cfg([*SWITCHED, f"algo={algo}", "algo.total_frames=400"])
            assert cfg.env.action_mode == "continuous"  # the plant's default
            printed = io.StringIO()
            with contextlib.redirect_stdout(printed):
                results = train_cli.run(cfg, out)
            cache[algo] = (results, out, printed.getvalue())
        return cache[algo]

    return get


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["dqn", "qlearning"])
def test_tank_with_a_discrete_algo_switches_to_the_flow_rates(runs, switched, algo):
    # The run switches to the chapter's five flow rates by itself, says so, and saves the
    # switched config (config.yaml, results.json and the checkpoint's env_config).
    results, out, printed = switched(algo)
    assert "needs discrete actions" in printed and "env.action_mode=discrete" in printed
    saved = yaml.safe_load((out / "config.yaml").read_text())
    assert saved["env"]["action_mode"] == "discrete"
    assert saved["env"]["flow_rates"] == [0.0, 0.5, 1.0, 1.5, 2.0]
    assert results["env_params"]["action_mode"] == "discrete"
    payload = torch.load(out / CHECKPOINT_NAME, weights_only=True)
    assert payload["env_config"]["action_mode"] == "discrete"
    # scored against the optimum over the flow rates: that of the run with the pair file
    with_pair_file, _ = runs("tank", "dqn")
    assert with_pair_file["env_params"]["action_mode"] == "discrete"
    optimal = results["policies"]["optimal"]["returns"]
    assert optimal == with_pair_file["policies"]["optimal"]["returns"]


# ------------------------------------------------------------------ bad overrides
@pytest.fixture
def in_process_cli(run_main):
    """Run ``python -m rl4eng.train ARGS`` as ``main()`` in this process (see conftest.run_main)."""
    return lambda args: run_main(train_cli.main, "rl4eng.train", args)


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["env=foo"], "foo"),
        (["algo=foo"], "foo"),
        (["foo=1"], "foo"),
        (["algo.foo=1"], "foo"),
        (["algo.total_frames=abc"], "algo.total_frames"),
        (["algo.gamma=2"], "algo.gamma"),
        (["algo.total_frames=0"], "algo.total_frames"),
        (["algo.num_envs=0"], "algo.num_envs"),
        (["algo.lr=-1"], "algo.lr"),
        (["logger=nope"], "nope"),
        (["eval.episodes=0"], "eval.episodes"),
        (["env=tank", "algo=dqn", "env.action_mode=continuous"], "env.action_mode"),
        (["env=tank", "algo=ppo", "eval.start={level:11}"], "level=11 is out of range"),
        (["env=tank", "algo=ppo", "algo.model=feedforward"], "algo.model=feedforward"),
        (  # the observer-based actor: the fix names the generic model
            ["env=tank_varying", "algo=ppo", "env.observer=false"],
            "or algo.model=mlp",
        ),
        (
            ["env=battery", "algo=dqn", "algo.model=resnet"],
            "algo.model=resnet is not one of the q_network models",
        ),
        (
            ["env=battery_market", "algo=dqn", "+algo.model_kwargs.hourz=3"],
            "algo.model_kwargs.hourz is not a setting of algo.model=afterstate",
        ),
        (
            [
                "env=battery_market",
                "algo=dqn",
                "algo.model=afterstate_plan",
                "+algo.model_kwargs.hours=30",
            ],
            "algo.model_kwargs.hours=30 is more than the 23 hours ahead",
        ),
    ],
    ids=lambda v: " ".join(v) if isinstance(v, list) else None,
)
def test_bad_override_is_a_one_line_error(tmp_path, in_process_cli, capsys, args, named):
    out = tmp_path / "run"
    assert in_process_cli([*args, f"hydra.run.dir={out}"]) == 2
    err = capsys.readouterr().err
    assert_one_line_error(err)
    assert named in err
    assert not (out / "results.json").exists()


@pytest.mark.slow
def test_bad_value_found_in_the_job_is_one_line_on_stderr(tmp_path):
    # The whole process, with an error that passes the pre-flight composition and is caught once
    # the job builds the plant: nothing else on stderr (no warning, no traceback), status 2.
    out = tmp_path / "run"
    proc = run_cli(
        ["-m", "rl4eng.train", "env=battery", "env.capacity=-1", *TINY, f"hydra.run.dir={out}"],
        tmp_path,
    )
    assert proc.returncode == 2
    assert_one_line_error(proc.stderr)
    assert "env.capacity" in proc.stderr
    assert not (out / "results.json").exists()


# ------------------------------------------------------------------ checkpoints
@pytest.mark.slow
@pytest.mark.parametrize(("env", "algo"), PAIRS, ids=[f"{e}-{a}" for e, a in PAIRS])
def test_checkpoint_loads_with_weights_only(runs, env, algo):
    results, out = runs(env, algo)
    payload = torch.load(out / CHECKPOINT_NAME, weights_only=True)
    assert payload["env"] == env and payload["algo"] == algo
    assert payload["train"]["frames"] == results["train"]["frames"]
    assert payload["config"]["seed"] == 0 and payload["env_config"]["name"] == env
    assert all(isinstance(v, torch.Tensor) for v in payload["agent"].values())


@pytest.mark.slow
@pytest.mark.parametrize(("env", "algo"), [("battery", "dqn"), ("tank", "ppo")])
def test_checkpoint_evaluation_reproduces_the_training_results(runs, tmp_path, env, algo):
    results, out = runs(env, algo)
    cfg = compose_cfg([f"checkpoint={out}", "eval.episodes=20", "eval.plots=false"], "evaluate")
    evaluate_checkpoint(cfg, tmp_path)
    again = json.loads((tmp_path / "results.json").read_text())
    assert again["algo"] == algo and again["eval"] == results["eval"]
    for name, entry in results["policies"].items():
        assert again["policies"][name]["returns"] == entry["returns"], name


@pytest.mark.slow
def test_checkpoint_evaluation_reports_the_env_the_agent_ran_on(switched, tmp_path):
    _, run, _ = switched("dqn")
    cfg = compose_cfg([f"checkpoint={run}", "eval.episodes=5", "eval.plots=false"], "evaluate")
    evaluate_checkpoint(cfg, tmp_path)
    again = json.loads((tmp_path / "results.json").read_text())
    assert again["policies"]["dqn"]["returns"]  # the agent was evaluated ...
    assert again["env_params"]["action_mode"] == "discrete"  # ... on the discrete plant
