"""A run's record is never overwritten, no write leaves its folder, nothing broken looks finished.

One test (or parametrised family) per fault: evaluate into a run's folder, a resume that would
rewrite a finished run or change what was trained, a planted symbolic link at any output of any
command, non-finite returns or weights, checks made late (after the run folder), a sweep job whose
results.json is corrupt, settings that contradict each other. Most run ``main()`` in this process
(``tests/conftest.py``).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from conftest import assert_one_line_error
from test_faults import TINY, compose_cfg, train_in_process

from rl4eng import cli as cli_module
from rl4eng import evaluate as ev_cli
from rl4eng import report as rep
from rl4eng.config import validate_config
from rl4eng.errors import ConfigError
from rl4eng.evaluate import cli as evaluate_cli
from rl4eng.run.checkpoint import CHECKPOINT_NAME
from rl4eng.run.loop import NonFiniteError


@pytest.fixture
def cli(in_process_cli):
    """``python -m rl4eng.<module> ARGS`` in this process (conftest.in_process_cli)."""
    return in_process_cli


# ------------------------------------------------------- settings that contradict each other
CONTRADICTIONS = [
    (
        ["env=battery", "algo=dqn", "algo.buffer_size=10", "algo.batch_size=512"],
        ["algo.batch_size=512", "algo.buffer_size=10", "replay buffer"],
    ),
    (
        [
            "env=tank",
            "algo=ppo",
            "algo.num_envs=4",
            "algo.steps_per_batch=8",
            "algo.minibatch_size=64",
        ],
        ["algo.minibatch_size=64", "32 frames", "algo.num_envs=4", "algo.steps_per_batch=8"],
    ),
    (
        ["env=gridworld", "algo=ppo", "algo.minibatch_size=4096"],
        ["algo.minibatch_size=4096", "2048 frames"],
    ),
]


@pytest.mark.parametrize(
    ("args", "named"), CONTRADICTIONS, ids=[" ".join(a) for a, _ in CONTRADICTIONS]
)
def test_settings_that_contradict_each_other_are_refused_before_any_folder(
    tmp_path, cli, args, named
):
    out = tmp_path / "out"
    code, _, err = cli("train", [*args, *TINY, f"hydra.run.dir={out}"])
    assert code == 2, err
    assert_one_line_error(err, *named)
    assert not out.exists()


def test_a_presets_minibatch_met_by_a_smaller_batch_asked_for_is_the_whole_batch(tmp_path):
    # tank's preset: minibatches of 2048; a quick run of 8 plants x 100 steps has 800 frames.
    cfg = compose_cfg(["env=tank", "algo=ppo", "algo.num_envs=8"])
    validate_config(cfg)  # not refused: only a minibatch_size given on the command line is
    from rl4eng.agents.ppo import PPOConfig

    with pytest.raises(ConfigError, match="algo.minibatch_size=2048 is more than the 800"):
        PPOConfig(num_envs=8, steps_per_batch=100, minibatch_size=2048).check_together(
            frozenset({"minibatch_size"})
        )


# ------------------------------------------------------------ evaluate into a run's folder
@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """A finished grid world Q-learning run (seed 3), never modified by the tests."""
    out = tmp_path_factory.mktemp("finished") / "run"
    train_in_process(["env=gridworld", "algo=qlearning", "seed=3", *TINY], out)
    return out


def copy_of(run: Path, where: Path) -> Path:
    shutil.copytree(run, where)
    return where


def snapshot(folder: Path, *, leave_out: tuple[str, ...] = ()) -> list[tuple[str, int, bytes]]:
    """Every file below ``folder`` with its modification time and content."""
    return sorted(
        (str(p), p.stat().st_mtime_ns, p.read_bytes())
        for p in folder.rglob("*")
        if p.is_file() and not any(part in leave_out for part in p.relative_to(folder).parts)
    )


EVALUATE_INTO = {
    "checkpoint": lambda run: [f"checkpoint={run}"],
    "baselines": lambda run: ["env=gridworld"],
}


@pytest.mark.parametrize("what", EVALUATE_INTO)
def test_evaluate_refuses_a_folder_holding_a_run(tmp_path, finished, cli, what):
    run = copy_of(finished, tmp_path / "run")
    before = snapshot(run)
    args = [*EVALUATE_INTO[what](run), "eval.episodes=5", "eval.plots=false"]
    code, _, err = cli("evaluate", [*args, f"hydra.run.dir={run}"])
    assert code == 2, err
    assert_one_line_error(err, f"hydra.run.dir={run} holds a run", "results.json", "fresh")
    assert snapshot(run) == before  # not even Hydra's .hydra/ was rewritten


def test_evaluate_refuses_a_run_folder_it_could_not_see_coming(
    tmp_path, finished, cli, monkeypatch
):
    # The command line may not name the folder in advance (an interpolated hydra.run.dir): the
    # evaluation itself refuses it, under its lock, before it writes a result.
    run = copy_of(finished, tmp_path / "run")
    before = snapshot(run, leave_out=(".hydra", "evaluate.log"))
    monkeypatch.setattr(evaluate_cli, "prepare_checkpoint", lambda args: args)
    code, _, err = cli("evaluate", ["env=gridworld", "eval.episodes=5", f"hydra.run.dir={run}"])
    assert code == 2, err
    assert_one_line_error(err, "holds a run")
    assert snapshot(run, leave_out=(".hydra", "evaluate.log")) == before


# ------------------------------------------------------- a finished run is never rewritten
def unfinished_copy(run: Path, where: Path) -> Path:
    """A copy of ``run`` as a run stopped after training, before its final write."""
    copy_of(run, where)
    (where / "results.json").unlink()
    return where


@pytest.mark.parametrize("preflight", [True, False], ids=["preflight", "in-the-run"])
def test_resuming_a_finished_run_says_it_is_finished_and_changes_nothing(
    tmp_path, finished, cli, monkeypatch, preflight
):
    run = copy_of(finished, tmp_path / "run")
    if not preflight:  # the run's own check, should a refusal ever get past the pre-flight
        monkeypatch.setitem(cli_module._VALIDATORS, "config", lambda cfg: None)
    leave_out = () if preflight else ("resume", "train.log")  # Hydra's records of the attempt
    before = snapshot(run, leave_out=leave_out)
    code, _, err = cli("train", [f"resume={run}"])
    assert code == 2, err
    assert_one_line_error(err, "is finished", f"python -m rl4eng.evaluate checkpoint={run}")
    assert snapshot(run, leave_out=leave_out) == before
    assert not (run / "failed.json").exists()


RESUME_CHANGES = [
    (["env.size=6"], ["env.size=6", "trains on env.size=4", "rl4eng.evaluate checkpoint="]),
    (["env.max_steps=9"], ["env.max_steps=9", "rl4eng.evaluate checkpoint="]),
    (["algo.alpha=0.5"], ["algo.alpha=0.5", "does not fit algo=qlearning", "algo.alpha=0.1"]),
    (["algo.eval_interval=64"], ["algo.eval_interval=64", "trained with algo.eval_interval=0"]),
    (["algo.total_frames=128"], ["algo.total_frames=128", "512 frames already"]),
]


@pytest.mark.parametrize(
    ("args", "named"), RESUME_CHANGES, ids=[" ".join(a) for a, _ in RESUME_CHANGES]
)
@pytest.mark.parametrize("finished_before", [True, False], ids=["finished", "stopped"])
def test_a_resume_cannot_change_what_was_trained(
    tmp_path, finished, cli, args, named, finished_before
):
    make = copy_of if finished_before else unfinished_copy
    run = make(finished, tmp_path / "run")
    before = snapshot(run)
    code, _, err = cli("train", [f"resume={run}", *args])
    assert code == 2, err
    assert_one_line_error(err, *named)
    assert snapshot(run) == before


def test_a_stopped_run_may_train_for_longer_and_repeats_its_own_result(tmp_path, finished, cli):
    run = unfinished_copy(finished, tmp_path / "run")
    code, out, err = cli("train", [f"resume={run}"])  # the same budget: the final write again
    assert code == 0, err
    again, first = (json.loads((f / "results.json").read_text()) for f in (run, finished))
    assert again["policies"]["qlearning"]["returns"] == first["policies"]["qlearning"]["returns"]
    assert again["history"] == first["history"]
    longer = unfinished_copy(finished, tmp_path / "longer")
    code, out, err = cli("train", [f"resume={longer}", "algo.total_frames=1024"])
    assert code == 0, err
    assert json.loads((longer / "results.json").read_text())["train"]["frames"] == 1024


# ------------------------------------------------ a sweep job whose results.json is corrupt
@pytest.mark.slow
def test_one_sweep_resume_recovers_a_job_whose_results_json_is_corrupt(tmp_path, cli):
    sweep = tmp_path / "sweep"
    grid = ["env=gridworld", "algo=qlearning", *TINY]
    code, _, err = cli("train", ["-m", *grid, "seed=0,1", f"hydra.sweep.dir={sweep}"])
    assert code == 0, err
    jobs = sorted(p for p in sweep.iterdir() if p.is_dir())
    assert len(jobs) == 2
    first = json.loads((jobs[0] / "results.json").read_text())
    other = snapshot(jobs[1], leave_out=("train.log",))
    (jobs[0] / "results.json").write_text('{"env": "gridworld", "policies": {"qlear')
    code, out, err = cli("train", ["-m", f"resume={sweep}"])
    assert code == 0, err
    recovered = json.loads((jobs[0] / "results.json").read_text())
    assert (
        recovered["policies"]["qlearning"]["returns"] == (first["policies"]["qlearning"]["returns"])
    )
    assert recovered["history"] == first["history"]
    assert f"resume: {jobs[1]} finished before: skipped" in out
    assert snapshot(jobs[1], leave_out=("resume", "train.log")) == other


# ------------------------------------------------------ a broken result never looks finished
# Each step's reward is a float32, two of them overflow: every return is infinite (a NaN
# parameter itself is refused by the plant's parameter table, before any work).
NAN_PLANT = ["env=gridworld", "env.step_reward=3e38"]


def test_non_finite_returns_are_an_error_and_no_result(tmp_path, cli):
    out = tmp_path / "e"
    code, _, err = cli("evaluate", [*NAN_PLANT, "eval.episodes=5", f"hydra.run.dir={out}"])
    assert code == 1, err
    assert_one_line_error(err, "returns on env=gridworld are not finite", "optimal on 5 of 5")
    assert not (out / "results.json").exists() and not (out / "comparison.md").exists()

    run = tmp_path / "run"
    code, _, err = cli("train", [*NAN_PLANT, "algo=qlearning", *TINY, f"hydra.run.dir={run}"])
    assert code == 1, err
    assert_one_line_error(err, "NonFiniteError", "inf")
    assert not (run / "results.json").exists() and (run / "failed.json").is_file()


def test_an_evaluation_with_a_nan_return_writes_nothing(tmp_path):
    from rl4eng.plants import build_env

    env = build_env({"name": "gridworld"}, batch_size=1)
    evaluation = ev_cli.evaluate(ev_cli.reference_policies(env, tune_seed=0), env, 4, 0)
    evaluation.results["random"].returns[2] = float("inf")
    with pytest.raises(NonFiniteError, match="random on 1 of 4"):
        ev_cli.write_outputs(tmp_path / "out", env, evaluation, {"env": "gridworld"})
    assert not (tmp_path / "out").exists()


def test_a_checkpoint_with_non_finite_weights_is_refused(tmp_path, finished, cli):
    run = unfinished_copy(finished, tmp_path / "run")
    payload = torch.load(run / CHECKPOINT_NAME, weights_only=True)
    name = "table.values"  # the Q-table, all NaN (the policies' views of it too)
    for key, tensor in payload["agent"].items():
        if key.endswith("values"):
            tensor.fill_(float("nan"))
    torch.save(payload, run / CHECKPOINT_NAME)  # a valid archive: its checksums match
    out = tmp_path / "e"
    code, _, err = cli("evaluate", [f"checkpoint={run}", "eval.episodes=5", f"hydra.run.dir={out}"])
    assert code == 2, err
    assert_one_line_error(err, "non-finite weights", name, str(run / CHECKPOINT_NAME))
    assert not out.exists()
    before = snapshot(run)
    code, _, err = cli("train", [f"resume={run}"])
    assert code == 2, err
    assert_one_line_error(err, "non-finite weights", str(run / CHECKPOINT_NAME))
    assert snapshot(run) == before


# ------------------------------------------------------- refused before any folder is made
def train_years_only(tmp_path: Path) -> Path:
    """A price file with 40 days of 2020 only: no validation (2023) or test (2024) year."""
    from test_prices import hourly, write

    return write(tmp_path, ["timestamp,price", *hourly(24 * 40, start_day="2020-01-01")])


LATE_CHECKS = {
    "a price file without held-out years": (
        lambda tmp: [
            "env=battery_market",
            "algo=qlearning",
            f"env.prices_csv={train_years_only(tmp)}",
        ],
        ["split='validation'"],
    ),
    "obs_scale of the wrong length": (
        lambda tmp: ["env=battery", "algo=dqn", "algo.obs_scale=[1,1,1,1,1]"],
        ["algo.obs_scale", "observes 6"],
    ),
    "obs_scale of zeros": (
        lambda tmp: ["env=battery", "algo=dqn", "algo.obs_scale=[0,0,0,0,0,0]"],
        ["algo.obs_scale=[0.0, 0.0", "other than 0"],
    ),
    "minibatch above the batch": (
        lambda tmp: ["env=tank", "algo=ppo", "algo.minibatch_size=1000000"],
        ["algo.minibatch_size=1000000"],
    ),
}


@pytest.mark.parametrize("case", LATE_CHECKS)
def test_checks_from_the_config_run_before_any_folder_is_made(tmp_path, cli, case):
    make, named = LATE_CHECKS[case]
    out = tmp_path / "out"
    code, _, err = cli("train", [*make(tmp_path), *TINY, f"hydra.run.dir={out}"])
    assert code == 2, err
    assert_one_line_error(err, *named)
    assert not out.exists()  # no .hydra/, train.log, failed.json or lock either


# ------------------------------------------------- no write follows a planted symbolic link
def plant(link: Path, outside: Path, *, dangling: bool) -> Path:
    """A symbolic link at ``link`` to a file outside the folder (or to none, ``dangling``)."""
    link.parent.mkdir(parents=True, exist_ok=True)
    if link.is_dir():
        shutil.rmtree(link)
    link.unlink(missing_ok=True)  # a resumed run's own file at that name
    target = outside / f"target-of-{link.name}"
    if not dangling:
        target.write_text("precious\n")
    link.symlink_to(target)
    return target


def assert_untouched(target: Path, *, dangling: bool) -> None:
    if dangling:
        assert not target.exists(), f"{target} was made through the link"
    else:
        assert target.read_text() == "precious\n", f"{target} was written through the link"


TRAIN_OUTPUTS = [
    "results.json",
    "comparison.md",
    "config.yaml",
    "checkpoint.pt",
    "failed.json",
    "learning_curve.png",
    "trajectories.png",
    "policy_view.png",
    "train.log",
    ".rl4eng.lock",
    ".hydra/config.yaml",
    "logs",
]
EVALUATE_OUTPUTS = [
    "results.json",
    "comparison.md",
    "trajectories.png",
    "policy_view.png",
    "evaluate.log",
    ".rl4eng.lock",
    ".hydra/overrides.yaml",
]
RESUME_OUTPUTS = [
    "train.log",
    ".rl4eng.lock",
    "results.json",
    "learning_curve.png",
    "trajectories.png",
    ".hydra/resume/overrides.yaml",
    "logs/scalars/train/reward.csv",
]
COMMAND_OUTPUTS = (
    [("train", name) for name in TRAIN_OUTPUTS]
    + [("evaluate", name) for name in EVALUATE_OUTPUTS]
    + [("resume", name) for name in RESUME_OUTPUTS]
)


@pytest.mark.parametrize("dangling", [False, True], ids=["to-a-file", "dangling"])
@pytest.mark.parametrize(
    ("command", "name"), COMMAND_OUTPUTS, ids=[f"{c}:{n}" for c, n in COMMAND_OUTPUTS]
)
def test_a_link_planted_at_any_output_of_a_command_is_refused(
    tmp_path, finished, cli, command, name, dangling
):
    outside = tmp_path / "outside"
    outside.mkdir()
    figures = ["eval.plots=true", "eval.policy_view=true"]
    if command == "resume":
        run = unfinished_copy(finished, tmp_path / "run")
        args = ["train", [f"resume={run}"]]
    else:
        run = tmp_path / "run"
        run.mkdir()
        if command == "train":
            args = ["train", ["env=gridworld", "algo=qlearning", *TINY, *figures]]
        else:
            args = ["evaluate", [f"checkpoint={finished}", "eval.episodes=5", *figures]]
        args[1].append(f"hydra.run.dir={run}")
    target = plant(run / name, outside, dangling=dangling)
    code, _, err = cli(*args)
    assert code == 2, err
    assert_one_line_error(err, str(run / name), "symbolic link")
    assert_untouched(target, dangling=dangling)
    assert (run / name).is_symlink()


REPORT_OUTPUTS = ["report.md", "report.csv", "gap_bars.png", "learning_curves.png"]


@pytest.mark.parametrize("name", REPORT_OUTPUTS)
def test_a_link_planted_at_a_report_output_is_refused(tmp_path, finished, capsys, name):
    out = tmp_path / "report"
    target = plant(out / name, tmp_path, dangling=False)
    assert rep.main([str(finished), "--quiet", "--out", str(out)]) == 2
    assert_one_line_error(capsys.readouterr().err, str(out / name), "symbolic link")
    assert_untouched(target, dangling=False)
    assert [p.name for p in out.iterdir()] == [name]  # nothing else written either


def test_a_run_in_code_refuses_a_planted_link_too(tmp_path):
    # No pre-flight for a plain run(cfg, out_dir): the run's claim of its folder refuses it.
    run = tmp_path / "run"
    target = plant(run / "learning_curve.png", tmp_path, dangling=False)
    with pytest.raises(ConfigError, match="symbolic link"):
        train_in_process(["env=gridworld", "algo=qlearning", *TINY, "eval.plots=true"], run)
    assert_untouched(target, dangling=False)
    assert sorted(p.name for p in run.iterdir()) == ["learning_curve.png"]


def test_every_way_of_writing_refuses_a_link_planted_after_the_checks(tmp_path):
    # A link planted while a command runs, after its folder was checked: each writer refuses
    # it at the write itself.
    import matplotlib.pyplot as plt

    from rl4eng.io import atomic_write, open_no_follow, write_json
    from rl4eng.plots import save_figure
    from rl4eng.run.logs import NoFollowFileHandler, csv_logger

    writers = {
        "atomic.txt": lambda p: atomic_write(p, "x"),
        "results.json": lambda p: write_json(p, {"a": 1}),
        "figure.png": lambda p: save_figure(plt.figure(), p),
        "append.log": lambda p: open_no_follow(p, "a").close(),
        "truncate.log": lambda p: open_no_follow(p, "wb").close(),
        "train.log": lambda p: NoFollowFileHandler(str(p)).close(),
        "logs/scalars/reward.csv": lambda p: csv_logger(tmp_path).log_scalar("reward", 1.0, 1),
    }
    for name, write in writers.items():
        target = plant(tmp_path / name, tmp_path, dangling=False)
        with pytest.raises(ConfigError, match="symbolic link"):
            write(tmp_path / name)
        assert_untouched(target, dangling=False)


def test_a_job_refusing_a_planted_link_writes_no_failure_record_through_it(
    tmp_path, cli, monkeypatch
):
    # The folder could not be checked before Hydra (as with an interpolated hydra.run.dir): the
    # job's own claim refuses it, and its failure record is not written through the link either.
    run = tmp_path / "run"
    run.mkdir()
    target = plant(run / "failed.json", tmp_path, dangling=False)
    monkeypatch.setitem(cli_module._PREPARERS, "config", lambda args: args)
    code, _, err = cli("train", ["env=gridworld", "algo=qlearning", *TINY, f"hydra.run.dir={run}"])
    assert code == 2, err
    assert_one_line_error(err, str(run / "failed.json"), "symbolic link")
    assert_untouched(target, dangling=False)
