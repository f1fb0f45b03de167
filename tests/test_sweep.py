"""Hydra multirun sweeps end to end: every launcher writes every run, failures stay in their folder
and make the sweep exit 1 with one line that names them.

Each sweep is a subprocess ``python -m rl4eng.train -m ...`` with tiny budgets on the grid world:
2 algorithms x 2 seeds x 2 values of ``env.pit``, where ``env.pit=[0,0]`` puts the pit on the
start cell. That value composes and passes the pre-flight check, and only fails inside the job,
when the plant is built: a real failure of one run in the middle of a sweep. Tests of the launchers
of the ``sweep`` extra are skipped without it (CI installs it).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from helpers import run_cli

from rl4eng import report as rep

TINY = [
    "env=gridworld",
    "algo.total_frames=2000",
    "eval.episodes=20",
    "periodic_eval_episodes=5",
    "eval.plots=false",
    "progress=false",
]
# 8 jobs: 4 that finish and 4 whose plant cannot be built (pit on the start cell).
SWEEP = ["algo=qlearning,dqn", "seed=0,1", "env.pit=[1,1],[0,0]"]


def sweep(tmp_path: Path, *launcher: str, sweep: list[str] = SWEEP, failures: int = 4) -> Path:
    """Run the sweep; with ``failures`` failed jobs it must end with one line and status 1."""
    out = tmp_path / "multirun"
    proc = run_cli(
        ["-m", "rl4eng.train", "-m", *sweep, *TINY, *launcher, f"hydra.sweep.dir={out}"],
        tmp_path,
    )
    if not failures:
        assert proc.returncode == 0, proc.stderr[-3000:]
        return out
    assert proc.returncode == 1, proc.stderr[-3000:]
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith(f"rl4eng: error: {failures} job(s) of the sweep failed (")
    assert "failed.json" in last and str(out) in last
    return out


def check_sweep(out: Path) -> None:
    """4 runs finished, 4 recorded as failed, and the report tables exactly the finished ones."""
    folders = sorted(p for p in out.iterdir() if p.is_dir() and not p.name.startswith("."))
    assert len(folders) == 8
    finished = [p for p in folders if (p / "results.json").exists()]
    failed = [p for p in folders if (p / "failed.json").exists()]
    assert len(finished) == 4 and len(failed) == 4
    assert not set(finished) & set(failed)
    for folder in failed:
        record = json.loads((folder / "failed.json").read_text())
        assert record["error"].startswith("ConfigError: ")
        assert "pit" in record["error"] and "Traceback" in record["traceback"]
        assert "env.pit=[0,0]" in record["job"]["overrides"]
    for folder in finished:
        results = json.loads((folder / "results.json").read_text())
        assert results["env_params"]["pit"] == [1, 1]

    report = rep.load_report([out])
    (group,) = report.groups
    assert group.label == "gridworld"
    agents = {r.policy: r.seeds for r in group.rows if r.kind == "agent"}
    assert agents == {"qlearning": 2, "dqn": 2}
    assert {r.policy for r in group.rows if r.kind != "agent"} == {"random", "optimal"}
    assert group.row("qlearning").score == pytest.approx(1.0)  # tabular Q solves the 4x4 grid
    assert len(report.skipped) == 4
    assert all(s.reason.startswith("failed: ConfigError") for s in report.skipped)
    assert rep.main([str(out), "--no-plots", "--quiet"]) == 0
    md = (out / "report.md").read_text()
    assert md.count("failed: ConfigError") == 4 and "4 run folder(s) skipped" in md


@pytest.mark.slow
def test_basic_launcher_sweep_and_report(tmp_path):
    check_sweep(sweep(tmp_path))


@pytest.mark.slow
def test_joblib_launcher_sweep_and_report(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    check_sweep(sweep(tmp_path, "hydra/launcher=joblib", "hydra.launcher.n_jobs=2"))


@pytest.mark.slow
def test_submitit_local_sweep_and_report(tmp_path):
    """The path of hydra/launcher=slurm, run locally: every job is a submitit subprocess."""
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    # 2 algos x 2 seeds, no failing jobs: submitit starts every job at once, and 8 Python
    # processes on a 2-core machine take over a minute; the failure path is the same function.
    out = sweep(tmp_path, "hydra/launcher=submitit_local", sweep=SWEEP[:2], failures=0)
    assert len(list(out.glob("*/results.json"))) == 4
    (group,) = rep.load_report([out]).groups
    assert {r.policy: r.seeds for r in group.rows if r.kind == "agent"} == {
        "qlearning": 2,
        "dqn": 2,
    }
    assert len(list(out.glob(".submitit/*"))) > 0


def test_slurm_launcher_config_composes():
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    from hydra import compose, initialize_config_dir

    from rl4eng.cli import CONF_DIR
    from rl4eng.config import register_configs

    register_configs()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(
            config_name="config",
            overrides=["hydra/launcher=slurm", "hydra.launcher.partition=gpu"],
            return_hydra_config=True,
        )
    launcher = cfg.hydra.launcher
    assert launcher._target_.endswith("submitit_launcher.SlurmLauncher")
    assert launcher.partition == "gpu"
    assert (launcher.timeout_min, launcher.cpus_per_task, launcher.gpus_per_node) == (120, 1, 0)
    assert launcher.mem_gb == 4 and launcher.array_parallelism == 64


@pytest.mark.slow
def test_optuna_search_maximises_the_score(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_optuna_sweeper")
    out = tmp_path / "search"
    proc = run_cli(
        [
            "-m",
            "rl4eng.train",
            "-m",
            "+search=battery_dqn",
            "hydra.sweeper.n_trials=2",
            "algo.total_frames=1024",
            "eval.episodes=10",
            "periodic_eval_episodes=5",
            f"hydra.sweep.dir={out}",
        ],
        tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert len(list(out.glob("*/results.json"))) == 2
    best = (out / "optimization_results.yaml").read_text()
    assert "best_value" in best and "algo.lr" in best
    results = [json.loads(p.read_text()) for p in out.glob("*/results.json")]
    # The objective is the last periodic evaluation's score, on validation starts, not the final
    # table's score on the evaluation starts (selecting on those would leak them).
    scores = [r["history"][-1]["eval_score"] for r in results]
    value = float(best.split("best_value:")[1].split()[0])
    assert value == pytest.approx(max(scores))  # direction: maximize
    assert all(r["policies"]["dqn"]["score"] != r["history"][-1]["eval_score"] for r in results)
    # The report gives one row per tried configuration, not one pooled "dqn".
    (group,) = rep.load_report([out]).groups
    assert len([r for r in group.rows if r.kind == "agent"]) == 2


@pytest.mark.slow
def test_a_rerun_of_a_fixed_sweep_exits_zero(tmp_path):
    """A fixed sweep into the failed one's folder is refused (the two would mix): a fresh one is 0.

    Issue 12 item 3: a new sweep never writes into a folder holding another (its multirun.yaml);
    ``-m resume=`` continues that one with its own overrides.
    """
    out = sweep(tmp_path, sweep=["algo=qlearning", "seed=0", "env.pit=[0,0]"], failures=1)
    (failed,) = out.glob("*/failed.json")
    proc = run_cli(
        ["-m", "rl4eng.train", "-m", "algo=qlearning", "seed=0", "env.pit=[1,1]", *TINY]
        + [f"hydra.sweep.dir={out}"],
        tmp_path,
    )
    assert proc.returncode == 2
    assert "holds another sweep" in proc.stderr and f"-m resume={out}" in proc.stderr
    assert failed.exists()  # the failed sweep as it was
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    out = sweep(fresh, sweep=["algo=qlearning", "seed=0", "env.pit=[1,1]"], failures=0)
    assert [p.name for p in out.glob("*/results.json")] == ["results.json"]


@pytest.mark.slow
def test_single_run_failure_is_one_line_and_nonzero(tmp_path):
    out = tmp_path / "run"
    proc = run_cli(
        [
            "-m",
            "rl4eng.train",
            *TINY,
            "algo=ppo",
            # A NaN scale of the 16-feature observation: fails once the network runs (a scale of
            # the wrong length, used here before, is now refused as a config error).
            "algo.obs_scale=[" + ",".join(["nan"] * 16) + "]",
            f"hydra.run.dir={out}",
        ],
        tmp_path,
    )
    assert proc.returncode == 1
    err = proc.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("rl4eng: error: RuntimeError: ")
    assert (out / "failed.json").exists() and not (out / "results.json").exists()
    # A config error keeps its exit status 2 (in a fresh folder: the one above holds a run).
    proc = run_cli(
        [
            "-m",
            "rl4eng.train",
            *TINY,
            "algo=qlearning",
            "env.pit=[0,0]",
            f"hydra.run.dir={tmp_path / 'other'}",
        ],
        tmp_path,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "pit" in proc.stderr


_HIDE_PLUGINS = """
import runpy, sys
class Hide:
    # Pretend the sweep extra is not installed.
    def find_spec(self, name, path=None, target=None):
        if name.startswith("hydra_plugins.hydra_"):
            raise ModuleNotFoundError(name)
sys.meta_path.insert(0, Hide())
sys.argv = ["rl4eng.train", *sys.argv[1:]]
runpy.run_module("rl4eng.train", run_name="__main__")
"""


@pytest.mark.slow
def test_missing_plugin_is_a_one_line_error_naming_the_extra(tmp_path):
    proc = run_cli(["-c", _HIDE_PLUGINS, "-m", "hydra/launcher=joblib", *TINY], tmp_path)
    assert proc.returncode == 2
    assert proc.stderr.strip() == (
        "rl4eng: error: hydra/launcher=joblib needs the sweep extra: pip install -e '.[sweep]'"
    )
    assert not (tmp_path / "outputs").exists()  # stopped before Hydra made a folder


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("hydra/launcher=submitit_local", "hydra/launcher=submitit_local needs"),
        ("hydra/launcher=slurm", "hydra/launcher=slurm needs"),
        ("hydra/sweeper=optuna", "hydra/sweeper=optuna needs"),
        ("+search=battery_dqn", "+search=battery_dqn uses hydra/sweeper=optuna, which needs"),
    ],
)
def test_every_plugin_choice_is_checked(monkeypatch, capsys, override, message):
    import importlib.util

    from rl4eng import cli

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util,
        "find_spec",
        lambda name, *a: None if name.startswith("hydra_plugins.") else real(name, *a),
    )
    with pytest.raises(SystemExit) as exit_:
        cli._check_plugins([override, "env=gridworld"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err == f"rl4eng: error: {message} the sweep extra: pip install -e '.[sweep]'"
    cli._check_plugins(["hydra/launcher=basic", "env=gridworld"])  # Hydra's own: no check


@pytest.mark.slow
def test_bench_quality_tiny(tmp_path, capsys):
    """The whole bench path on tiny runs: sweep, report, target table (all FAIL but gridworld)."""
    from rl4eng.bench.quality import ALGOS, ENVS, TARGETS, VARIANTS, main

    out = tmp_path / "bench"
    assert main(["--tiny", "--seeds", "1", "--jobs", "2", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "launcher: " in printed and "## Targets" in printed
    # one row per target every plant declares, none MISSING
    assert printed.count("**PASS**") + printed.count("**FAIL**") == len(TARGETS)
    runs = len(ENVS) * len(ALGOS) + len(VARIANTS)
    assert f"{runs}/{runs} runs finished" in printed
    for name in ("report.md", "report.csv", "targets.md", "gap_bars.png"):
        assert (out / name).exists()
    # a variant's runs have a folder and a report of their own, and the defaults' report
    # leaves them out
    assert VARIANTS and (out / "variants" / "battery_market_dqn_0" / "report.md").exists()
    # the variant's sweep ran beside the defaults' (joblib), its log in its folder
    variant_log = (out / "variants" / "battery_market_dqn_0" / "sweep.log").read_text()
    assert "env.price_info=day_ahead" in variant_log.splitlines()[0]
    assert "day_ahead" not in (out / "sweep.log").read_text()
    assert "[variants/battery_market_dqn_0] " in printed and "skipped" not in printed
    assert "dqn (env.price_info=day_ahead env_algo=battery_market_dqn_plan)" in printed
    assert "day_ahead" not in (out / "report.md").read_text()
