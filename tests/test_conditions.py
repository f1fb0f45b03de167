"""Tests of the condition sets: ``python -m rl4eng.evaluate [checkpoint=RUN] conditions=<set>``."""

from __future__ import annotations

import json

import pytest
from conftest import assert_one_line_error
from omegaconf import OmegaConf

from rl4eng import evaluate as ev_cli
from rl4eng.bench.conditions import aggregate, check_targets
from rl4eng.cli import CONF_DIR
from rl4eng.evaluate import condition_params

#: a small set from the tank grid: 2 grid conditions and one extra, few starts (the budget).
SMALL = [
    "conditions=tank_grid",
    "conditions.grid.setpoint=[3.0,7.0]",
    "conditions.grid.outlet_coefficient=[0.5]",
    "conditions.grid.measurement_noise_std=[0.0]",
    "~conditions.extra.setpoint_step",
    "~conditions.extra.inflow_disturbance",
    "conditions.figure=[area_2]",
    "eval.episodes=6",
]


#: a tiny PPO run on the varying tank (its checkpoint is what the tests judge).
TINY = [
    "env=tank_varying",
    "algo=ppo",
    "algo.total_frames=1000",
    "algo.num_envs=8",
    "eval.episodes=4",
    "periodic_eval_episodes=2",
    "eval.plots=false",
    "progress=false",
]

#: one torch thread per module (tests/conftest.py): the cores are shared.
pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture
def in_process_cli(run_main):
    return lambda args: run_main(ev_cli.main, "rl4eng.evaluate", args)


@pytest.fixture(scope="module")
def tiny_agent(tmp_path_factory):
    """A tiny PPO run on the varying tank (its checkpoint is all the tests need)."""
    from test_train import compose_cfg

    from rl4eng import train as train_cli

    out = tmp_path_factory.mktemp("tank_varying_ppo")
    train_cli.run(compose_cfg(TINY), out)
    return out


def test_the_tank_grid_is_setpoint_x_outlet_x_noise_and_three_extras():
    conditions = condition_params(OmegaConf.load(CONF_DIR / "conditions" / "tank_grid.yaml"))
    assert len(conditions) == 3 * 3 * 2 + 3
    assert conditions["sp=3 k=0.4 noise=0"] == {
        "setpoint": 3.0,
        "outlet_coefficient": 0.4,
        "measurement_noise_std": 0.0,
    }
    assert conditions["area_2"] == {"area": 2.0}
    assert conditions["setpoint_step"]["setpoint_steps"] == [[50, 7.0]]


@pytest.mark.slow
def test_the_baselines_alone_on_a_condition_set(tmp_path, in_process_cli, capsys):
    out = tmp_path / "run"
    args = ["env=tank_varying", *SMALL, f"hydra.run.dir={out}"]
    assert in_process_cli(args) == 0
    printed = capsys.readouterr().out
    results = json.loads((out / "results.json").read_text())
    assert results["agent"] is None and results["lead"] == "pid_tuned"
    assert list(results["conditions"]) == ["sp=3 k=0.5 noise=0", "sp=7 k=0.5 noise=0", "area_2"]
    area = results["conditions"]["area_2"]
    assert area["params"] == {"area": 2.0}
    # each condition is a fixed plant: the training distribution is off, its optimum exact
    assert area["env_params"]["area_range"] is None and area["env_params"]["area"] == 2.0
    assert area["optimal_is_exact"] and area["optimal_label"] == "optimal"
    assert {"pid", "pid_tuned", "mpc", "mpc_nominal", "optimal"} <= set(area["policies"])
    assert area["policies"]["pid"]["score"] == 0.0
    assert area["policies"]["optimal"]["score"] == 1.0
    assert "| condition | `pid_tuned` | `mpc` |" in printed
    assert (out / "conditions.png").is_file()


@pytest.mark.slow
def test_an_oracle_observing_agent_carries_the_oracle_name_in_train_and_evaluate(
    tmp_path, in_process_cli
):
    from test_train import compose_cfg

    from rl4eng import train as train_cli

    overrides = [
        "env=tank_varying",
        "env.oracle_observation=true",
        "algo=ppo",
        "algo.obs_scale=[]",
        "algo.total_frames=400",
        "algo.num_envs=4",
        "eval.episodes=2",
        "periodic_eval_episodes=2",
        "eval.plots=false",
        "progress=false",
    ]
    trained = train_cli.run(compose_cfg(overrides), tmp_path / "run")
    # The training run's table names it as the grid does: never plain `ppo`.
    assert trained["algo"] == "ppo_oracle"
    assert "ppo_oracle" in trained["policies"] and "ppo" not in trained["policies"]
    out = tmp_path / "judged"
    args = [f"checkpoint={tmp_path / 'run'}", "eval.episodes=2", "eval.plots=false"]
    assert in_process_cli([*args, f"hydra.run.dir={out}"]) == 0
    judged = json.loads((out / "results.json").read_text())
    assert judged["algo"] == "ppo_oracle" and "ppo_oracle" in judged["policies"]


@pytest.mark.slow
def test_an_agent_on_a_condition_set_worst_last_with_p_beats(
    tmp_path, tiny_agent, in_process_cli, capsys
):
    out = tmp_path / "grid"
    noisy = "conditions.grid.measurement_noise_std=[0.0,0.1]"
    args = [f"checkpoint={tiny_agent}", *SMALL, noisy, "eval.plots=false", f"hydra.run.dir={out}"]
    assert in_process_cli(args) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["agent"] == "ppo" and results["env"] == "tank_varying"
    conditions = results["conditions"]
    assert len(conditions) == 5
    noisy_one = conditions["sp=3 k=0.5 noise=0.1"]
    assert not noisy_one["optimal_is_exact"]
    assert noisy_one["optimal_label"] == "optimal (oracle: reads the true level)"
    ppo = noisy_one["policies"]["ppo"]
    assert set(ppo["p_beats"]) == {"pid", "pid_tuned", "mpc", "mpc_nominal", "random"}
    assert all(0.0 <= p <= 1.0 for p in ppo["p_beats"].values())
    # the table: one row per condition, the agent's worst condition at the bottom
    rows = [
        line
        for line in (out / "comparison.md").read_text().splitlines()
        if line.startswith("| ") and not line.startswith("| condition")
    ]
    assert len(rows) == 5
    scores = [float(r.split("|")[2]) for r in rows]
    assert scores == sorted(scores, reverse=True)
    worst = min(conditions, key=lambda n: conditions[n]["policies"]["ppo"]["score"])
    assert results["worst_condition"] == worst and rows[-1].startswith(f"| {worst} |")
    assert "oracle: reads the true level" in rows[0] + rows[-1] or any("oracle" in r for r in rows)


def test_a_seeds_run_on_a_condition_set_is_each_seed_judged_alone(
    tmp_path, in_process_cli, fresh_cache
):
    """``checkpoint=SEEDS_RUN conditions=...``: each seed's grid in ``OUT/seed<s>/``, the one it
    has judged alone (the baselines' part of each condition made once for both)."""
    from helpers import run_results
    from test_train import compose_cfg

    from rl4eng import train as train_cli
    from rl4eng.run import shared

    run = tmp_path / "run"
    train_cli.run(compose_cfg([*TINY, "seeds=[0,1]"]), run)
    both, alone = tmp_path / "both", tmp_path / "alone"
    args = [*SMALL, "eval.plots=false"]
    assert in_process_cli([f"checkpoint={run}", *args, f"hydra.run.dir={both}"]) == 0
    shared.clear()  # seed 1 alone, as a process of its own
    assert in_process_cli([f"checkpoint={run / 'seed1'}", *args, f"hydra.run.dir={alone}"]) == 0
    assert run_results(both / "seed1") == run_results(alone)
    assert run_results(both / "seed0")["seed"] == 0


@pytest.mark.parametrize(
    ("extra", "named"),
    [
        (["+conditions.extra.bad={outlet:0.3}"], "outlet"),
        (["conditions.grid.setpoint=[11.0]"], "sp=11"),
        (["conditions=nope"], "nope"),
    ],
    ids=["unknown-parameter", "out-of-range", "unknown-set"],
)
def test_a_bad_condition_is_a_one_line_error(tmp_path, in_process_cli, capsys, extra, named):
    out = tmp_path / "run"
    args = ["env=tank_varying", "conditions=tank_grid", *extra, f"hydra.run.dir={out}"]
    assert in_process_cli(args) == 2
    err = capsys.readouterr().err
    assert_one_line_error(err, named)
    assert not (out / "results.json").exists()


def test_the_bench_aggregates_seeds_and_checks_the_targets():
    def run(seed: int, ppo: float, p_pid: float) -> dict:
        def entry(params, env_params, label="optimal"):
            policies = {
                "ppo": {"score": ppo, "p_beats": {"pid_tuned": p_pid, "mpc": 0.4}},
                "pid_tuned": {"score": 0.95},
                "mpc": {"score": 0.99},
            }
            return {
                "params": params,
                "env_params": env_params,
                "optimal_label": label,
                "policies": policies,
            }

        train = {"area_range": [0.7, 1.5], "outlet_coefficient_range": [0.35, 0.65]}
        clean = {"area": 1.0, "outlet_coefficient": 0.4, "measurement_noise_std": 0.0}
        return {
            "agent": "ppo",
            "seed": seed,
            "compared": ["ppo", "pid_tuned", "mpc"],
            "train_env_params": train,
            "conditions": {
                "k=0.4": entry({"outlet_coefficient": 0.4}, clean),
                "area_2": entry({"area": 2.0}, {**clean, "area": 2.0, "outlet_coefficient": 0.5}),
            },
        }

    summary = aggregate([run(0, 0.97, 0.6), run(1, 0.99, 0.8)])
    assert summary["conditions"]["k=0.4"]["scores"]["ppo"] == pytest.approx(0.98)
    assert summary["conditions"]["k=0.4"]["p_beats"]["pid_tuned"] == pytest.approx(0.7)
    checks = {c["target"].split(":")[0]: c for c in check_targets(summary)}
    clean = next(c for t, c in checks.items() if t.startswith("noise-free"))
    assert clean["passed"] and clean["measured"] == "0.980"
    assert next(c for t, c in checks.items() if t.startswith("outlet"))["passed"] is False
    reported = next(c for t, c in checks.items() if t.startswith("outside"))
    assert reported["passed"] is None and "area_2" in reported["target"]
    assert not any(t.startswith("a setpoint step") for t in checks)  # none in this set


def test_the_bench_trains_an_algorithms_seeds_in_one_process_unless_told_otherwise(tmp_path):
    from rl4eng.bench import conditions as bench

    def command(*argv, jobs=2):
        return bench.train_command(tmp_path, bench._parser().parse_args(list(argv)), jobs)

    together = command("--seeds", "3", "--algos", "ppo")
    assert "seeds=[0,1,2]" in together and not any(a.startswith("seed=") for a in together)
    assert "threads=2" in together  # one process: it has both cores
    assert "threads=1" in command("--seeds", "3")  # ppo and dqn beside each other: one each
    apart = command("--seeds", "3", "--algos", "ppo", "--separate-processes")
    assert "seed=0,1,2" in apart and "threads=1" in apart


@pytest.mark.parametrize("together", [False, True], ids=["one process per seed", "seeds=[...]"])
def test_the_bench_writes_its_tables_into_the_docs_from_a_finished_run(tmp_path, capsys, together):
    """`bench conditions --from OUT --docs DIR`: the tables between the page's markers, nothing
    else; the runs of a job that trained its seeds in one process are found in its seed folders."""
    import shutil

    from rl4eng.bench import conditions as bench
    from rl4eng.bench.docs import marker

    out = tmp_path / "bench"
    for seed, score in ((0, 0.97), (1, 0.99)):
        run = out / "train" / f"{seed}_tank_varying_ppo_seed{seed}"
        grid = run / "tank_grid"
        if together:  # a seeds job, judged as one: JOB/tank_grid/seed<s>/
            job = out / "train" / "0_tank_varying_ppo_seeds0-1"
            run, grid = job / f"seed{seed}", job / "tank_grid" / f"seed{seed}"
            job.mkdir(parents=True, exist_ok=True)
            (job / "seeds.json").write_text(json.dumps({"seeds": [0, 1], "overrides": []}))
        grid.mkdir(parents=True)
        run.mkdir(parents=True, exist_ok=True)
        train = {"wall_s": 12.0, "trained_with": [0, 1]} if together else {"wall_s": 10.0 + seed}
        (run / "results.json").write_text(json.dumps({"train": train}))
        env = {"area": 1.0, "outlet_coefficient": 0.4, "measurement_noise_std": 0.0}
        policies = {
            "ppo": {"score": score, "p_beats": {"pid_tuned": 0.7, "mpc": 0.4}},
            "pid_tuned": {"score": 0.95},
            "mpc": {"score": 0.99},
        }
        results = {
            "algo": "ppo",
            "agent": "ppo",
            "seed": seed,
            "compared": ["ppo", "pid_tuned", "mpc"],
            "train_env_params": {"outlet_coefficient_range": [0.35, 0.65]},
            "conditions": {
                "k=0.4": {
                    "params": {"outlet_coefficient": 0.4},
                    "env_params": env,
                    "optimal_label": "optimal",
                    "policies": policies,
                }
            },
        }
        (grid / "results.json").write_text(json.dumps(results))
    docs_dir = tmp_path / "docs"
    (docs_dir / "results").mkdir(parents=True)
    page = docs_dir / "results" / "conditions.md"
    begin, end = marker("conditions", None, False), marker("conditions", None, True)
    page.write_text(f"# by hand\n\n{begin}\nold\n{end}\n\nafter\n")
    assert bench.main(["--from", str(out), "--docs", str(docs_dir)]) == 0
    assert "docs: wrote" in capsys.readouterr().out
    text = page.read_text()
    assert text.startswith(f"# by hand\n\n{begin}\n") and text.endswith(f"{end}\n\nafter\n")
    block = text[text.index(begin) : text.index(end)]
    assert "\nold\n" not in block and "### ppo: mean score over seeds [0, 1]" in block
    trained = "12.0 s per job of seeds trained together" if together else "10.5 s per run"
    assert f"(training {trained} on average)" in block
    assert "| k=0.4 | 0.980 | 0.950 | 0.990 | 0.70 | 0.40 | `optimal` |" in block
    assert "| ppo | noise-free" in block and "**PASS**" in block
    # a page without its markers: one line, and the page as it was
    page.write_text("# by hand\n")
    assert bench.main(["--from", str(out), "--docs", str(docs_dir)]) == 2
    assert_one_line_error(capsys.readouterr().err, "--no-docs")
    assert page.read_text() == "# by hand\n"
    shutil.rmtree(out / "train")
    page.write_text(f"{begin}\n{end}\n")
    assert bench.main(["--from", str(out), "--docs", str(docs_dir)]) == 2
    assert_one_line_error(capsys.readouterr().err, "no finished grid evaluation")
