"""``--help`` of the commands: the groups they compose, their choices, every field with its doc."""

from __future__ import annotations

import pytest
from conftest import assert_one_line_error

from rl4eng import evaluate as ev_cli
from rl4eng import train as train_cli
from rl4eng.config import conf_dir
from rl4eng.help import dataclass_docs, docstring_args

#: the env choices an unknown one is answered with: every conf/env/*.yaml, sorted.
ENV_CHOICES = ", ".join(sorted(p.stem for p in (conf_dir() / "env").glob("*.yaml")))


def _help(run_main, capsys, main, prog, args) -> str:
    assert run_main(main, prog, args) in (0, None)
    return capsys.readouterr().out


def test_train_help_lists_groups_choices_and_documented_fields(run_main, capsys):
    out = _help(run_main, capsys, train_cli.main, "rl4eng.train", ["--help"])
    assert "_schema" not in out  # the typed configs are no choices
    choices = ENV_CHOICES.replace("battery,", "battery*,", 1)  # the default marked
    assert f"  env             {choices}" in out
    assert "  algo            dqn*, ppo, qlearning" in out
    assert "hydra/launcher  basic*, joblib, slurm, submitit_local, submitit_slurm" in out
    assert "+search" in out and "conf/env_algo/battery_dqn.yaml" in out
    # key: type = value (the composed one, with the dataclass default where they differ), doc
    assert "  seed: int = 0\n      seed of everything random in training" in out
    assert "  algo.learning_starts: int = 5000\n" in out  # conf/env_algo/battery_dqn.yaml
    assert "  algo.lr_end: float = 0.0001\n" in out
    assert "  algo.num_envs: int = 256\n" in out
    # a yaml value beside its dataclass default; a setting derived from the plant when null
    assert "  algo.eval_interval: int | None = 50000   (dataclass default: null)" in out
    assert "  algo.lr: float = 0.001\n      Adam learning rate at the start" in out
    assert "  eval.policy_view: bool = false" in out
    assert "  env.capacity: float = 10.0\n      battery capacity in kWh (> 0)." in out


def test_help_follows_the_overrides(run_main, capsys):
    out = _help(run_main, capsys, train_cli.main, "rl4eng.train", ["env=tank", "algo=ppo", "-h"])
    assert "  env             " + ENV_CHOICES.replace("tank,", "tank*,") in out
    assert "  algo.eval_interval: int | None = 51200" in out  # conf/env_algo/tank_ppo.yaml
    assert "  env.setpoint: float = 5.0\n      target level in m" in out
    assert "env.capacity" not in out


def test_help_lists_the_chosen_models_settings(run_main, capsys):
    args = ["env=tank_varying", "algo=ppo", "--help"]
    out = _help(run_main, capsys, train_cli.main, "rl4eng.train", args)
    assert "algo.model_kwargs.* (algo.model=feedforward: PPO's actor as the observed" in out
    assert "  algo.model_kwargs.feedback: str = corrective_gain\n      the feedback added" in out
    args = ["env=battery_market", "algo=dqn", "algo.model=afterstate_plan", "--help"]
    out = _help(run_main, capsys, train_cli.main, "rl4eng.train", args)
    assert "  algo.model_kwargs.hours: int = 0\n      plan over this many" in out
    out = _help(run_main, capsys, train_cli.main, "rl4eng.train", ["--help"])
    assert "algo.model_kwargs.*" not in out  # the plain MLP has no settings


def test_evaluate_help_lists_only_what_evaluate_composes(run_main, capsys):
    out = _help(run_main, capsys, ev_cli.main, "rl4eng.evaluate", ["--help"])
    assert "  env             " + ENV_CHOICES.replace("tank,", "tank*,") in out
    assert "algo" not in out.split("Fields")[0] and "logger" not in out
    assert "  checkpoint: str | None = null\n      a checkpoint of a trained agent" in out


def test_help_with_a_bad_choice_is_one_line(run_main, capsys):
    assert run_main(train_cli.main, "rl4eng.train", ["env=nope", "--help"]) == 2
    err = capsys.readouterr().err
    assert_one_line_error(err, "nope", ENV_CHOICES)


def test_docs_are_read_from_comments_and_docstrings():
    from rl4eng.agents.ppo import PPOConfig
    from rl4eng.plants import TankLevelEnv

    docs = dataclass_docs(PPOConfig)
    assert docs["total_frames"] == "frames (plant-steps) to collect in total."  # from AlgoConfig
    args = docstring_args(TankLevelEnv)
    assert args["flow_rates"].startswith("the discrete inflows in m^3/s")
    assert "kwargs" in args and "kwargs" not in args["setpoint_steps"]


@pytest.mark.parametrize("argv", [["--help"], ["-h"]])
def test_bench_help_is_usage_not_an_error(argv, capsys):
    from rl4eng.bench.__main__ import main

    assert main(argv) == 0
    out, err = capsys.readouterr()
    assert out.startswith("usage: python -m rl4eng.bench") and "rl4eng: error" not in out + err
    assert main([]) == 2
    assert_one_line_error(capsys.readouterr().err, "no benchmark given")
