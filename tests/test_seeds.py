"""``seeds=[...]``: several seeds in one process, each a run of its own (rl4eng.run.seeds)."""

from __future__ import annotations

import json

import pytest
from conftest import assert_one_line_error
from helpers import run_results

from rl4eng.run import shared

pytestmark = pytest.mark.usefixtures("one_thread")

#: a tank PPO run of seconds: its baselines (a tuned PID, the DP optimum) are what is shared.
TANK = [
    "env=tank",
    "algo=ppo",
    "algo.total_frames=2048",
    "algo.num_envs=8",
    "algo.steps_per_batch=128",
    "algo.eval_interval=1024",
    "eval.episodes=20",
    "periodic_eval_episodes=5",
    "eval.plots=false",
    "progress=false",
]


def test_each_seed_is_the_run_it_would_be_in_a_process_of_its_own(
    tmp_path, in_process_cli, fresh_cache
):
    both = tmp_path / "both"
    args = [*TANK, "seeds=[3,4]", "stack_seeds=false", f"hydra.run.dir={both}"]
    code, out, err = in_process_cli("train", args)
    assert code == 0, err
    assert "seeds: seed 4: ppo score" in out
    alone = tmp_path / "alone"
    shared.clear()  # seed 4 alone builds its baselines itself, as a process of its own would
    code, _, err = in_process_cli("train", [*TANK, "seed=4", f"hydra.run.dir={alone}"])
    assert code == 0, err
    assert run_results(both / "seed4") == run_results(alone)
    assert run_results(both / "seed3")["seed"] == 3
    assert json.loads((both / "seeds.json").read_text())["seeds"] == [3, 4]


def test_the_baselines_are_built_and_evaluated_once_per_plant(
    tmp_path, in_process_cli, fresh_cache, monkeypatch
):
    built, evaluated = [], []
    build, evaluate = shared.reference_policies, shared.evaluate

    def counted_build(env, **kwargs):
        built.append(env.name)
        return build(env, **kwargs)

    def counted_evaluate(policies, *args, **kwargs):
        evaluated.append(sorted(policies))
        return evaluate(policies, *args, **kwargs)

    monkeypatch.setattr(shared, "reference_policies", counted_build)
    monkeypatch.setattr(shared, "evaluate", counted_evaluate)
    code, _, err = in_process_cli("train", [*TANK, "seeds=[0,1,2]", f"hydra.run.dir={tmp_path}"])
    assert code == 0, err
    assert built == ["tank"]  # the periodic and the final plant are one configuration here
    baselines = [p for p in evaluated if "optimal" in p]
    assert len(baselines) == 2  # the periodic starts and the final ones, once each
    assert len(list(tmp_path.glob("seed*/results.json"))) == 3


def test_a_seeds_run_resumes_as_a_whole(tmp_path, in_process_cli, fresh_cache):
    run = tmp_path / "run"
    code, _, err = in_process_cli("train", [*TANK, "seeds=[0,1]", f"hydra.run.dir={run}"])
    assert code == 0, err
    before = {s: run_results(run / f"seed{s}") for s in (0, 1)}
    # As after a kill during seed 1's final evaluation: its checkpoint is there, its results not.
    (run / "seed1" / "results.json").unlink()
    code, out, err = in_process_cli("train", [f"resume={run}"])
    assert code == 0, err
    assert "seed 0 finished before" in out and "resume: continuing" in out
    assert {s: run_results(run / f"seed{s}") for s in (0, 1)} == {
        0: before[0],
        1: {**before[1], "resumed_from_frame": 2048},
    }


def test_a_fresh_run_into_a_seeds_folder_is_refused(tmp_path, in_process_cli, fresh_cache):
    (tmp_path / "seeds.json").write_text('{"seeds": [0], "overrides": []}\n')
    code, _, err = in_process_cli("train", [*TANK, "seed=0", f"hydra.run.dir={tmp_path}"])
    assert code == 2
    assert_one_line_error(err, str(tmp_path))


@pytest.mark.parametrize(
    ("given", "named"),
    [
        ("seeds=[]", "seeds"),
        ("seeds=[1,1]", "distinct"),
        ("seeds=[-1]", "seeds"),
    ],
)
def test_bad_seeds_are_one_line_errors(tmp_path, in_process_cli, given, named):
    code, _, err = in_process_cli("train", [*TANK, given, f"hydra.run.dir={tmp_path / 'r'}"])
    assert code == 2
    assert_one_line_error(err, named)
    assert not (tmp_path / "r").exists()


def test_seeds_and_resume_together_are_refused(tmp_path, in_process_cli):
    code, _, err = in_process_cli("train", [*TANK, "seeds=[0,1]", f"resume={tmp_path}"])
    assert code == 2
    assert "rl4eng: error:" in err and "Traceback" not in err


def test_evaluate_of_a_seeds_folder_judges_each_seed_with_the_baselines_once(
    tmp_path, in_process_cli, fresh_cache, monkeypatch
):
    """``evaluate checkpoint=SEEDS_RUN``: each seed judged into ``OUT/seed<s>/`` as
    ``checkpoint=SEEDS_RUN/seed<s>`` judges it alone, the baselines built and evaluated once."""
    run = tmp_path / "run"
    code, _, err = in_process_cli("train", [*TANK, "seeds=[0,1]", f"hydra.run.dir={run}"])
    assert code == 0, err
    shared.clear()
    built = []
    build = shared.reference_policies

    def counted_build(env, **kwargs):
        built.append(env.name)
        return build(env, **kwargs)

    monkeypatch.setattr(shared, "reference_policies", counted_build)
    both = tmp_path / "both"
    args = ["eval.episodes=20", "eval.plots=false"]
    code, out, err = in_process_cli(
        "evaluate", [f"checkpoint={run}", *args, f"hydra.run.dir={both}"]
    )
    assert code == 0, err
    assert built == ["tank"] and "seed1 of" in out
    for seed in (0, 1):
        shared.clear()  # alone, as a process of its own
        alone = tmp_path / f"alone{seed}"
        code, _, err = in_process_cli(
            "evaluate", [f"checkpoint={run / f'seed{seed}'}", *args, f"hydra.run.dir={alone}"]
        )
        assert code == 0, err
        ours = run_results(both / f"seed{seed}")
        assert ours == run_results(alone) and ours["seed"] == seed


def test_a_seeds_job_is_named_after_its_seeds(tmp_path, in_process_cli, fresh_cache):
    """A sweep's job of ``seeds=[...]`` says which seeds its folder holds (``seed0`` would name
    one run)."""
    from rl4eng.config import seeds_label

    assert seeds_label(3) == "seed3" and seeds_label(0, [2, 5]) == "seeds2-5"
    sweep = tmp_path / "sweep"
    grid = [
        "env=gridworld",
        "algo=qlearning",
        "algo.total_frames=512",
        "algo.eval_interval=0",
        "eval.episodes=5",
        "eval.plots=false",
        "progress=false",
    ]
    code, _, err = in_process_cli("train", ["-m", *grid, "seeds=[0,1]", f"hydra.sweep.dir={sweep}"])
    assert code == 0, err
    job = sweep / "0_gridworld_qlearning_seeds0-1"
    assert sorted(p.parent.name for p in job.glob("seed*/results.json")) == ["seed0", "seed1"]


def test_a_seeds_folder_is_no_checkpoint_and_lists_its_seeds_in_order(tmp_path):
    from rl4eng.errors import ConfigError
    from rl4eng.run.checkpoint import (
        CHECKPOINT_NAME,
        SEEDS_FILE,
        resolve_checkpoint,
        seeds_checkpoints,
    )

    (tmp_path / SEEDS_FILE).write_text("{}")
    for seed in (10, 2):
        (tmp_path / f"seed{seed}").mkdir()
        (tmp_path / f"seed{seed}" / CHECKPOINT_NAME).write_bytes(b"")
    (tmp_path / "seed3").mkdir()  # no checkpoint: not a seed that can be judged
    assert seeds_checkpoints(tmp_path) == [tmp_path / "seed2", tmp_path / "seed10"]
    with pytest.raises(ConfigError, match=r"is a seeds run .*e\.g\. .*seed2$"):
        resolve_checkpoint(tmp_path)
    assert seeds_checkpoints(tmp_path / "seed2") == []  # a seed's own folder is a plain run
    assert resolve_checkpoint(tmp_path / "seed2") == tmp_path / "seed2" / CHECKPOINT_NAME
