"""Tests of rl4eng.report on hand-made results.json files: known means, intervals, probabilities.

The expected values are computed here with numpy directly (the same percentile bootstrap as
rl4eng.stats: 2000 resamples from ``default_rng(0)``), never with the report's own helpers.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from rl4eng import report as rep
from rl4eng.bench.quality import TARGETS, Target, check_targets, sweep_command

RESAMPLES = 2000


def np_bootstrap(values) -> tuple[float, float]:
    """The 95% percentile bootstrap interval of the mean, written out with numpy."""
    x = np.asarray(values, dtype=np.float64)
    rng = np.random.default_rng(0)
    index = rng.integers(0, len(x), size=(RESAMPLES, len(x)))
    low, high = np.quantile(x[index].mean(axis=1), [0.025, 0.975])
    return float(low), float(high)


def np_iqm(values) -> float:
    x = np.sort(np.asarray(values, dtype=np.float64))
    n = len(x)
    return float(x[int(np.floor(0.25 * n)) : int(np.ceil(0.75 * n))].mean())


# Tank (continuous): 6 evaluation starts shared by every policy of an env config.
PID = [-20.0, -22.0, -18.0, -25.0, -21.0, -24.0]
PID_TUNED = [-10.0, -11.0, -9.5, -12.0, -10.5, -11.5]
OPTIMAL = [-9.0, -10.0, -9.0, -11.0, -10.0, -11.0]
# Four seeds of ppo; seed 2 ties pid_tuned on start 0 (a tie counts one half).
PPO = {
    0: [-9.5, -10.5, -9.2, -11.5, -10.2, -11.2],
    1: [-12.0, -10.8, -9.8, -11.8, -10.8, -11.9],
    2: [-10.0, -10.2, -9.1, -11.2, -10.4, -11.1],
    3: [-19.0, -23.0, -17.0, -26.0, -20.0, -25.0],
}
# Tank (discrete flow rates): another optimum, other baselines.
D_PID = [-21.0, -23.0, -19.0, -26.0, -22.0, -25.0]
D_OPTIMAL = [-9.5, -10.5, -9.5, -11.5, -10.5, -11.5]
DQN = {
    0: [-10.0, -11.0, -10.0, -12.0, -11.0, -12.0],
    1: [-22.0, -11.5, -10.5, -27.0, -11.0, -12.5],
}


def score_of(returns, ref, opt) -> float:
    r, rr, ro = (float(np.mean(x)) for x in (returns, ref, opt))
    return (r - rr) / (ro - rr)


def entry(returns, ref, opt, **metrics) -> dict:
    return {
        "return_mean": float(np.mean(returns)),
        "score": score_of(returns, ref, opt),
        "metrics": {k: float(v) for k, v in metrics.items()},
        "returns": [float(r) for r in returns],
    }


def write_run(
    folder: Path,
    *,
    env: str,
    algo: str,
    seed: int,
    agent: list[float],
    baselines: dict[str, list[float]],
    optimal: list[float],
    reference: str,
    env_params: dict,
    wall_s: float = 1.0,
    history: list[dict] | None = None,
    algo_cfg: dict | None = None,
) -> Path:
    folder.mkdir(parents=True)
    ref = baselines[reference]
    policies = {
        name: entry(r, ref, optimal, mse=-np.mean(r) / 100) for name, r in baselines.items()
    }
    policies["optimal"] = entry(optimal, ref, optimal, mse=-np.mean(optimal) / 100)
    policies[algo] = entry(agent, ref, optimal, mse=-np.mean(agent) / 100)
    results = {
        "env": env,
        "algo": algo,
        "seed": seed,
        "env_params": {"name": env, **env_params},
        "train": {"frames": 1000, "wall_s": wall_s},
        "history": history or [],
        "periodic_eval": {
            "episodes": 6,
            "references": {n: float(np.mean(r)) for n, r in baselines.items()}
            | {"optimal": float(np.mean(optimal))},
        },
        "eval": {"episodes": len(agent), "seed": 1000},
        "reference": reference,
        "policies": policies,
    }
    (folder / "results.json").write_text(json.dumps(results))
    if algo_cfg is not None:
        import yaml

        (folder / "config.yaml").write_text(yaml.safe_dump({"algo": algo_cfg, "tune_seed": 1}))
    return folder


@pytest.fixture
def sweep(tmp_path: Path) -> Path:
    """A multirun-like folder: 4 ppo seeds (continuous), 2 dqn seeds (discrete), 4 broken runs."""
    root = tmp_path / "multirun"
    for seed, returns in PPO.items():
        history = [
            {"frames": 500, "eval_return": -20.0 + seed},
            {"frames": 1000, "eval_return": float(np.mean(returns))},
        ]
        write_run(
            root / f"{seed}_tank_ppo_seed{seed}",
            env="tank",
            algo="ppo",
            seed=seed,
            agent=returns,
            baselines={"pid": PID, "pid_tuned": PID_TUNED},
            optimal=OPTIMAL,
            reference="pid",
            env_params={"action_mode": "continuous"},
            wall_s=10.0 + seed,
            history=history,
        )
    for seed, returns in DQN.items():
        write_run(
            root / f"{4 + seed}_tank_dqn_seed{seed}",
            env="tank",
            algo="dqn",
            seed=seed,
            agent=returns,
            baselines={"pid": D_PID},
            optimal=D_OPTIMAL,
            reference="pid",
            env_params={"action_mode": "discrete"},
            wall_s=2.0,
        )
    failed = root / "6_tank_dqn_seed2"
    failed.mkdir()
    (failed / "failed.json").write_text(json.dumps({"error": "NonFiniteError: loss became nan"}))
    unfinished = root / "7_tank_dqn_seed3"
    (unfinished / ".hydra").mkdir(parents=True)
    broken = root / "8_tank_dqn_seed4"
    broken.mkdir()
    (broken / "results.json").write_text('{"env": "tank", "algo": ')
    partial = root / "9_tank_dqn_seed5"
    partial.mkdir()
    (partial / "results.json").write_text(json.dumps({"env": "tank", "algo": "dqn"}))
    (root / "multirun.yaml").write_text("hydra: {}\n")
    return root


def test_groups_by_action_mode_with_their_own_optimum(sweep):
    report = rep.load_report([sweep])
    labels = [g.label for g in report.groups]
    assert labels == ["tank (continuous)", "tank (discrete)"]
    cont, disc = report.groups
    assert {r.policy for r in cont.rows} == {"ppo", "pid", "pid_tuned", "optimal"}
    assert {r.policy for r in disc.rows} == {"dqn", "pid", "optimal"}
    assert disc.row("optimal").return_mean == pytest.approx(np.mean(D_OPTIMAL))
    assert cont.row("optimal").return_mean == pytest.approx(np.mean(OPTIMAL))
    # Baselines and optimum count once per env config; agents count their seeds.
    assert cont.row("ppo").seeds == 4 and disc.row("dqn").seeds == 2
    assert cont.row("pid").seeds is None and cont.row("pid").score_ci is None
    assert cont.row("optimal").score == pytest.approx(1.0)
    assert cont.row("pid").score == pytest.approx(0.0)


def test_score_mean_interval_iqm_across_seeds(sweep):
    report = rep.load_report([sweep])
    row = report.groups[0].row("ppo")
    scores = [score_of(PPO[s], PID, OPTIMAL) for s in sorted(PPO)]
    assert row.score == pytest.approx(np.mean(scores))
    low, high = np_bootstrap(scores)
    assert row.score_ci[0] == pytest.approx(low, abs=1e-12)
    assert row.score_ci[1] == pytest.approx(high, abs=1e-12)
    assert row.score_iqm == pytest.approx(np_iqm(scores))
    assert np_iqm(scores) != pytest.approx(np.mean(scores))  # the IQM really drops seed 3
    assert row.return_mean == pytest.approx(np.mean([np.mean(r) for r in PPO.values()]))
    assert row.metrics["mse"] == pytest.approx(np.mean([-np.mean(r) / 100 for r in PPO.values()]))
    assert row.wall_s == pytest.approx(np.mean([10.0, 11.0, 12.0, 13.0]))


def test_paired_win_probability_pooled_over_seeds(sweep):
    report = rep.load_report([sweep])
    row = report.groups[0].row("ppo")
    for baseline, b in (("pid", PID), ("pid_tuned", PID_TUNED)):
        outcomes = []
        for returns in PPO.values():
            for a_i, b_i in zip(returns, b, strict=True):
                outcomes.append(1.0 if a_i > b_i else 0.5 if a_i == b_i else 0.0)
        p, low, high = row.wins[baseline]
        assert p == pytest.approx(np.mean(outcomes))
        assert (low, high) == pytest.approx(np_bootstrap(outcomes), abs=1e-12)
    # Seed 3 loses to pid on starts 1, 3, 5 (and wins the others): 21/24.
    assert row.wins["pid"][0] == pytest.approx(21 / 24)
    assert not report.groups[0].row("pid").wins


def test_one_seed_has_no_interval_and_baseline_rows_are_shared(tmp_path):
    write_run(
        tmp_path / "a",
        env="gridworld",
        algo="qlearning",
        seed=0,
        agent=[9.5, 9.5],
        baselines={"random": [-10.0, 9.5]},
        optimal=[9.5, 9.5],
        reference="random",
        env_params={},
    )
    report = rep.load_report([tmp_path / "a"])
    (group,) = report.groups
    row = group.row("qlearning")
    assert row.seeds == 1 and row.score == pytest.approx(1.0)
    assert all(math.isnan(c) for c in row.score_ci)
    assert row.wins["random"][0] == pytest.approx(0.75)  # one win, one tie
    assert "1.000" in rep.group_table(group)


def test_skipped_runs_are_listed_with_reasons(sweep):
    report = rep.load_report([sweep])
    reasons = {s.path.name: s.reason for s in report.skipped}
    assert reasons["6_tank_dqn_seed2"] == "failed: NonFiniteError: loss became nan"
    assert reasons["7_tank_dqn_seed3"].startswith("no results.json")
    assert reasons["8_tank_dqn_seed4"].startswith("unreadable results.json")
    assert reasons["9_tank_dqn_seed5"].startswith("unusable results.json")
    assert len(report.runs) == 6


def test_a_seeds_run_is_its_seeds_not_its_job_folder(tmp_path):
    job = tmp_path / "0_tank_ppo_seeds0-1"
    for seed in (0, 1):
        write_run(
            job / f"seed{seed}",
            env="tank",
            algo="ppo",
            seed=seed,
            agent=PPO[seed],
            baselines={"pid": PID},
            optimal=OPTIMAL,
            reference="pid",
            env_params={"action_mode": "continuous"},
        )
    (job / ".hydra").mkdir()  # Hydra's job folder: the seeds run's, no run of its own
    (job / "seeds.json").write_text('{"seeds": [0, 1, 2]}')
    (job / "seed2").mkdir()  # a seed that did not finish
    report = rep.load_report([tmp_path])
    assert sorted(r.path.name for r in report.runs) == ["seed0", "seed1"]
    assert [(s.path.name, s.reason[:15]) for s in report.skipped] == [("seed2", "no results.json")]


def test_variants_with_other_hyperparameters_get_their_own_rows(tmp_path):
    for i, lr in enumerate((0.001, 0.001, 0.01)):
        write_run(
            tmp_path / f"{i}",
            env="tank",
            algo="ppo",
            seed=i,
            agent=PPO[i],
            baselines={"pid": PID},
            optimal=OPTIMAL,
            reference="pid",
            env_params={"action_mode": "continuous"},
            algo_cfg={"name": "ppo", "lr": lr, "epochs": 10},
        )
    (group,) = rep.load_report([tmp_path]).groups
    assert group.row("ppo (lr=0.001)").seeds == 2
    assert group.row("ppo (lr=0.01)").seeds == 1


def test_observation_settings_share_a_group_other_plants_do_not(tmp_path):
    common = dict(env="tank", baselines={"pid": D_PID}, optimal=D_OPTIMAL, reference="pid")
    write_run(
        tmp_path / "dqn",
        algo="dqn",
        seed=0,
        agent=DQN[0],
        env_params={"action_mode": "discrete", "n_level_bins": 20},
        **common,
    )
    # Another discretisation of the same plant: same reference and optimum, one comparison.
    write_run(
        tmp_path / "qlearning",
        algo="qlearning",
        seed=0,
        agent=DQN[1],
        env_params={"action_mode": "discrete", "n_level_bins": 100},
        **common,
    )
    # Another setpoint is another plant: other optimum returns, its own table.
    write_run(
        tmp_path / "other",
        algo="dqn",
        seed=0,
        agent=DQN[0],
        env="tank",
        baselines={"pid": D_PID},
        optimal=[r + 0.5 for r in D_OPTIMAL],
        reference="pid",
        env_params={"action_mode": "discrete", "n_level_bins": 20, "setpoint": 6.0},
    )
    report = rep.load_report([tmp_path])
    labels = sorted(g.label for g in report.groups)
    assert len(labels) == 2 and labels[0].startswith("tank (discrete), ")
    assert any("env.setpoint=6.0" in label for label in labels)
    shared = next(g for g in report.groups if len(g.rows) == 4)
    assert {r.policy for r in shared.rows} == {"dqn", "qlearning", "pid", "optimal"}
    assert any("`env.n_level_bins` (dqn: 20; qlearning: 100)" in n for n in shared.notes)


def test_learning_curve_is_the_mean_score_over_seeds(sweep):
    group = rep.load_report([sweep]).groups[0]
    curve = group.curves["ppo"]
    assert curve["frames"] == [500.0, 1000.0]
    # In score against the periodic references of each run (here: the mean returns).
    ref, opt = np.mean(PID), np.mean(OPTIMAL)
    first = [(r - ref) / (opt - ref) for r in (-20.0, -19.0, -18.0, -17.0)]
    assert curve["mean"][0] == pytest.approx(np.mean(first))
    scores = [score_of(PPO[s], PID, OPTIMAL) for s in sorted(PPO)]
    assert curve["mean"][1] == pytest.approx(np.mean(scores))
    assert (curve["lo"][0], curve["hi"][0]) == pytest.approx(np_bootstrap(first), abs=1e-12)


def test_a_recorded_score_is_the_curve(tmp_path):
    run = write_run(
        tmp_path / "0_tank_ppo_seed0",
        env="tank",
        algo="ppo",
        seed=0,
        agent=PPO[0],
        baselines={"pid": PID},
        optimal=OPTIMAL,
        reference="pid",
        env_params={},
        history=[{"frames": 0, "eval_return": -99.0, "eval_score": 0.25}],
    )
    assert rep.load_report([run]).groups[0].curves["ppo"]["mean"] == [0.25]


def test_provenance_is_in_the_report_and_a_mix_is_named(sweep, tmp_path):
    def stamp(folder: Path, commit: str, torch_version: str) -> None:
        path = folder / "results.json"
        data = json.loads(path.read_text())
        data["provenance"] = {
            "commit": commit,
            "dirty": False,
            "versions": {"torch": torch_version, "numpy": "2.0"},
            "python": "3.11.7",
            "cpu": "a CPU",
            "threads": 1,
            "time": "2026-01-01T00:00:00+00:00",
        }
        path.write_text(json.dumps(data))

    runs = [r.path for r in rep.find_runs([sweep])[0]]
    for run in runs:
        stamp(run, "a" * 40, "2.13.0")
    out = tmp_path / "same"
    rep.write_report(rep.load_report([sweep]), out, plots=False)
    md = (out / "report.md").read_text()
    assert "commit `aaaaaaaaaa`" in md and "torch 2.13.0" in md
    assert "different code or libraries" not in md
    stamp(runs[0], "b" * 40, "2.14.0")
    rep.write_report(rep.load_report([sweep]), out, plots=False)
    md = (out / "report.md").read_text()
    assert "**The runs come from different code or libraries**" in md
    assert f"commit: {'b' * 40}, {'a' * 40}" in md  # in the order of the runs
    assert "torch: 2.14.0, 2.13.0" in md and "numpy" not in md.split("different code")[1]


@pytest.mark.slow
def test_main_writes_markdown_csv_and_plots(sweep, capsys):
    assert rep.main([str(sweep)]) == 0
    md = (sweep / "report.md").read_text()
    assert "## tank (continuous)" in md and "## tank (discrete)" in md
    assert "![Learning curves](learning_curves.png)" in md
    assert "![Gap to the optimum](gap_bars.png)" in md
    header = md.split("## tank")[0]
    assert "PID (`pid`) for the tank" in header and "**1** the exact optimum" in header
    assert "2 to 4 seeds per agent" in header and "4 run folder(s) skipped" in header
    assert "6_tank_dqn_seed2`: failed: NonFiniteError" in md
    for png in ("learning_curves.png", "gap_bars.png"):
        assert (sweep / png).stat().st_size > 1000
    with (sweep / "report.csv").open() as f:
        rows = list(csv.DictReader(f))
    ppo = next(r for r in rows if r["policy"] == "ppo")
    scores = [score_of(PPO[s], PID, OPTIMAL) for s in sorted(PPO)]
    assert float(ppo["score_mean"]) == pytest.approx(np.mean(scores))
    assert float(ppo["score_ci_low"]) == pytest.approx(np_bootstrap(scores)[0], abs=1e-12)
    assert ppo["seeds"] == "4" and ppo["group"] == "tank (continuous)"
    assert float(ppo["p_beats_pid"]) == pytest.approx(21 / 24)
    assert next(r for r in rows if r["policy"] == "pid")["seeds"] == ""
    out = capsys.readouterr().out
    assert "skipped" in out and "6 runs in 2 env config(s), 4 skipped" in out


def test_glob_and_out(sweep, tmp_path):
    out = tmp_path / "only_ppo"
    assert rep.main([str(sweep / "*_tank_ppo_*"), "--out", str(out), "--no-plots"]) == 0
    md = (out / "report.md").read_text()
    assert "## tank (continuous)" in md and "tank (discrete)" not in md
    assert not (out / "gap_bars.png").exists()


@pytest.mark.parametrize("make", ["empty", "missing", "only_failed"])
def test_no_runs_is_a_one_line_error(tmp_path, capsys, make):
    path = tmp_path / "sweep"
    if make != "missing":
        path.mkdir()
    if make == "only_failed":
        (path / "0_x").mkdir()
        (path / "0_x" / "failed.json").write_text('{"error": "ValueError: boom"}')
    assert rep.main([str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rl4eng: error: ") and "\n" not in err
    if make == "only_failed":
        assert "ValueError: boom" in err


# ---------------------------------------------------------------------------------- bench targets
def test_targets_pass_and_fail_from_the_measured_means(tmp_path):
    for seed in range(2):
        write_run(
            tmp_path / f"t{seed}",
            env="tank",
            algo="ppo",
            seed=seed,
            agent=OPTIMAL,  # score exactly 1
            baselines={"pid": PID},
            optimal=OPTIMAL,
            reference="pid",
            env_params={"action_mode": "continuous"},
        )
        write_run(
            tmp_path / f"d{seed}",
            env="tank",
            algo="dqn",
            seed=seed,
            agent=DQN[seed],
            baselines={"pid": D_PID},
            optimal=D_OPTIMAL,
            reference="pid",
            env_params={"action_mode": "discrete"},
        )
    report = rep.load_report([tmp_path])
    targets = [
        Target("tank", "continuous", "ppo", "score", 0.995),
        Target("tank", "discrete", "dqn", "score", 0.97),
        Target("battery", None, "dqn", "optimal_savings_share", 0.99),
    ]
    table, ok = check_targets(report, targets)
    lines = table.strip().splitlines()[2:]
    assert "**PASS**" in lines[0] and "| 2 |" in lines[0]
    assert "**FAIL**" in lines[1]
    assert "**MISSING**" in lines[2]
    assert not ok
    assert check_targets(report, targets[:1])[1]
    assert len(TARGETS) == 14


def test_bench_command_runs_every_pair_through_multirun(tmp_path):
    cmd = sweep_command(tmp_path, seeds=5, jobs=3, tiny=True, joblib=True, overrides=["device=cpu"])
    assert cmd[1:4] == ["-m", "rl4eng.train", "-m"]
    assert "env=tank,battery,gridworld,battery_market" in cmd and "algo=ppo,dqn,qlearning" in cmd
    # the seeds of a pair train in one process (each the run it would be alone) ...
    assert "seeds=[0,1,2,3,4]" in cmd and "progress=false" in cmd
    # ... or one process each
    separate = sweep_command(tmp_path, seeds=5, jobs=3, tiny=True, joblib=True, separate=True)
    assert "seed=0,1,2,3,4" in separate and not any(c.startswith("seeds=") for c in separate)
    assert "hydra/launcher=joblib" in cmd and "hydra.launcher.n_jobs=3" in cmd
    assert any(c.startswith("algo.total_frames=") for c in cmd) and cmd[-1] == "device=cpu"
    basic = sweep_command(tmp_path, seeds=1, jobs=None, tiny=False, joblib=False)
    assert not any("launcher" in c for c in basic) and "seeds=[0]" in basic
    # a variant: its env and algo only, its settings after the bench's
    variant = sweep_command(
        tmp_path,
        seeds=2,
        jobs=None,
        tiny=True,
        joblib=False,
        overrides=["env_algo=x"],
        envs=["battery_market"],
        algos=["dqn"],
    )
    assert "env=battery_market" in variant and "algo=dqn" in variant
    assert variant[-1] == "env_algo=x" and "seeds=[0,1]" in variant
