"""Tests of the paired evaluation harness, its command line and rl4eng.stats.

In-process: pairing (every policy from the same starts), the optimum against every baseline on
every start, the score scale, bad input through ``rl4eng.evaluate.main()`` (it stops in the
pre-flight check), and the statistics against independent numpy computations.
Subprocesses (``python -m rl4eng.evaluate``, run from a temporary folder): the documented shape of
``results.json`` for each env with its companion files. (The whole-process check that an error
is one line on stderr and nothing else is tests/test_train.py's: both commands share
``rl4eng.cli.run_hydra``.)
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import assert_one_line_error
from helpers import run_cli

from rl4eng import evaluate as ev_cli
from rl4eng.evaluate import evaluate, reference_policies
from rl4eng.plants import make_env
from rl4eng.plants.tank.baselines import chapter_pid
from rl4eng.random_policy import RandomPolicy
from rl4eng.stats import bootstrap_ci, interquartile_mean, paired_win_probability

EVAL_SEED = 1000  # the standard evaluation set (rl4eng.config.EVAL_SEED)

#: the plants and action modes evaluated in-process.
CASES = {
    "tank": ("tank", {}),
    "tank_discrete": ("tank", {"action_mode": "discrete"}),
    "battery": ("battery", {}),
    "gridworld": ("gridworld", {}),
}
#: what starts an episode, per plant (the gridworld always starts at (0, 0)).
START_KEY = {"tank": "level", "battery": "charge", "gridworld": "position"}
#: names of the policies in results.json, per env (baselines in registry order, then optimal).
POLICIES = {
    "tank": ["pid", "pid_tuned", "random", "optimal"],
    "battery": ["hold", "rule", "rule_tuned", "random", "optimal"],
    "gridworld": ["random", "optimal"],
}
REFERENCE = {"tank": "pid", "battery": "hold", "gridworld": "random"}
METRICS = {
    "tank": ["mse", "iae", "ise", "overshoot", "settling_time", "inflow_total_variation"],
    "battery": ["daily_cost", "savings_vs_hold", "optimal_savings_share", "energy_throughput"],
    "gridworld": ["success", "pit", "steps"],
}


#: one torch thread per module (tests/conftest.py): the cores are shared.
pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def evaluations():
    """case -> Evaluation of every baseline and the optimum on 32 standard starts (computed once)."""
    out = {}
    for case, (name, params) in CASES.items():
        env = make_env(name, **params)
        out[case] = evaluate(
            reference_policies(env), env, episodes=32, seed=EVAL_SEED, keep_trajectories=True
        )
    return out


# ------------------------------------------------------------------ the paired harness
@pytest.mark.parametrize("case", list(CASES))
def test_every_policy_sees_the_same_starts(evaluations, case):
    evaluation = evaluations[case]
    name = CASES[case][0]
    key = START_KEY[name]
    assert list(evaluation.results) == POLICIES[name]
    starts = {p: r.trajectory[key][:, 0] for p, r in evaluation.results.items()}
    first = starts[POLICIES[name][0]]
    assert first.shape[0] == 32
    for policy, start in starts.items():
        assert torch.equal(start, first), policy
    if name != "gridworld":
        assert first.unique().numel() == 32  # 32 different starts, shared by every policy


def test_another_eval_seed_gives_other_starts_and_the_same_seed_the_same():
    env = make_env("tank")
    policies = {"pid": chapter_pid(env)}
    a = evaluate(policies, env, 10, seed=EVAL_SEED, keep_trajectories=True)
    b = evaluate(policies, env, 10, seed=EVAL_SEED, keep_trajectories=True)
    c = evaluate(policies, env, 10, seed=EVAL_SEED + 1, keep_trajectories=True)

    def level0(e):
        return e.results["pid"].trajectory["level"][:, 0]

    assert torch.equal(level0(a), level0(b))
    assert torch.equal(a.results["pid"].returns, b.results["pid"].returns)
    assert not torch.equal(level0(a), level0(c))


def test_a_policy_listed_under_two_names_is_evaluated_once():
    # A plant's best baseline can be its ``optimal`` (a declared plant of more than two states):
    # the same object, so its episodes are run once and serve both names.
    env = make_env("tank")
    calls = []

    def counted():
        pid = chapter_pid(env)
        pid.register_forward_hook(lambda *_: calls.append(1))
        return pid

    alone = evaluate({"pid": counted()}, env, 6, seed=EVAL_SEED)
    steps = len(calls)
    pid = counted()
    both = evaluate({"pid": pid, "optimal": pid, "again": counted()}, env, 6, seed=EVAL_SEED)
    assert steps > 0 and len(calls) == 3 * steps  # pid once, its second name not, "again" once
    for name in ("pid", "optimal", "again"):
        assert torch.equal(both.results[name].returns, alone.results["pid"].returns)


def test_noise_is_common_to_every_policy():
    # Common random numbers: the measurement noise of step t of episode i is the same draw
    # whatever the policy does (the plant's draws never depend on the state).
    env = make_env("tank", measurement_noise_std=0.2, inflow_disturbance_std=0.05)
    policies = {"pid": chapter_pid(env), "random": RandomPolicy(env, seed=0)}
    evaluation = evaluate(policies, env, 8, seed=EVAL_SEED, keep_trajectories=True)
    noise = {}
    for name, result in evaluation.results.items():
        level = result.trajectory["next", "level"][..., 0]
        assert level.min() > 0.5 and level.max() < 9.5  # the measurement is not clipped
        noise[name] = result.trajectory["next", "observation"][..., 0] - level
    torch.testing.assert_close(noise["pid"], noise["random"], rtol=0, atol=1e-6)
    assert noise["pid"].std() > 0.1
    assert not torch.equal(
        evaluation.results["pid"].trajectory["next", "level"],
        evaluation.results["random"].trajectory["next", "level"],
    )


#: how far a baseline may come above the optimum on one start. The battery and grid world optima
#: are exact (float32 sums: 1e-5). The tank optimum is a DP on a level grid read by linear
#: interpolation (refining the grid moves its mean by < 0.1 %, see tests/test_optimal.py), so a
#: baseline may beat it on one start by at most 0.1 % of the optimal return (+ 1e-3).
TOLERANCE = {"tank": (1e-3, 1e-3), "battery": (0.0, 1e-5), "gridworld": (0.0, 1e-5)}


@pytest.mark.parametrize("case", list(CASES))
def test_optimum_beats_or_equals_every_baseline_on_every_start(evaluations, case):
    evaluation = evaluations[case]
    rel, abs_ = TOLERANCE[CASES[case][0]]
    optimal = evaluation.results["optimal"].returns.double()
    slack = rel * optimal.abs() + abs_
    for policy, result in evaluation.results.items():
        baseline = result.returns.double()
        assert baseline.shape == optimal.shape == (32,)
        worst = (baseline - optimal - slack).max().item()
        assert worst <= 0.0, f"{policy} beats the optimum by {worst + slack.max().item():.6f}"


@pytest.mark.parametrize("case", list(CASES))
def test_score_is_0_for_the_reference_and_1_for_the_optimum(evaluations, case):
    evaluation = evaluations[case]
    summary = evaluation.summary()
    reference = REFERENCE[CASES[case][0]]
    assert evaluation.reference == reference
    assert summary[reference]["score"] == pytest.approx(0.0, abs=1e-12)
    assert summary["optimal"]["score"] == pytest.approx(1.0, abs=1e-12)
    assert summary[reference]["score_ci95"] == pytest.approx([0.0, 0.0], abs=1e-12)
    assert summary["optimal"]["score_ci95"] == pytest.approx([1.0, 1.0], abs=1e-12)
    ref = evaluation.results[reference].returns.double().mean().item()
    opt = evaluation.results["optimal"].returns.double().mean().item()
    for policy, result in evaluation.results.items():
        expected = (result.returns.double().mean().item() - ref) / (opt - ref)
        assert summary[policy]["score"] == pytest.approx(expected, rel=1e-9, abs=1e-12)
        assert summary[policy]["returns"] == pytest.approx(result.returns.double().tolist())
        lo, hi = summary[policy]["return_ci95"]
        assert lo <= summary[policy]["return_mean"] <= hi


# ------------------------------------------------------------------ the command line
def assert_png(path: Path) -> None:
    assert path.is_file() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", path


@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "seed"),
    [("tank", None), ("battery", 7), ("gridworld", None)],
    ids=["tank", "battery-eval.seed=7", "gridworld"],
)
def test_command_writes_the_documented_results(tmp_path, name, seed):
    out = tmp_path / "run"
    args = [f"env={name}", f"hydra.run.dir={out}", "eval.episodes=20"]
    if seed is not None:
        args.append(f"eval.seed={seed}")
    proc = run_cli(["-m", "rl4eng.evaluate", *args], tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads((out / "results.json").read_text())

    seed = EVAL_SEED if seed is None else seed
    assert results["env"] == name and results["algo"] is None
    assert results["eval"] == {"episodes": 20, "seed": seed}
    assert results["reference"] == REFERENCE[name]
    assert list(results["policies"]) == POLICIES[name]
    for policy, entry in results["policies"].items():
        assert isinstance(entry["return_mean"], float), policy
        lo, hi = entry["return_ci95"]
        assert lo <= entry["return_mean"] <= hi
        assert isinstance(entry["score"], float)
        assert set(METRICS[name]) <= set(entry["metrics"]), policy
        assert all(isinstance(v, float) for v in entry["metrics"].values())
        assert len(entry["returns"]) == 20
    policies = results["policies"]
    assert policies[REFERENCE[name]]["score"] == pytest.approx(0.0, abs=1e-12)
    assert policies["optimal"]["score"] == pytest.approx(1.0, abs=1e-12)
    if name == "battery":
        assert policies["hold"]["metrics"]["savings_vs_hold"] == 0.0
        assert policies["optimal"]["metrics"]["optimal_savings_share"] == pytest.approx(1.0)
    if name == "gridworld":
        optimal = policies["optimal"]["metrics"]
        assert (optimal["success"], optimal["pit"], optimal["steps"]) == (1.0, 0.0, 6.0)
        assert policies["optimal"]["return_mean"] == pytest.approx(9.5)

    # the companion files
    table = (out / "comparison.md").read_text()
    for policy in POLICIES[name]:
        assert f"`{policy}`" in table
    assert results["plots"]
    for plot in results["plots"]:
        assert_png(out / plot)

    # the command evaluated what the library evaluates with the same settings (so the
    # eval.episodes and eval.seed overrides reached the harness)
    env = make_env(name)
    library = evaluate(reference_policies(env), env, 20, seed).summary()
    for policy in POLICIES[name]:
        assert policies[policy]["returns"] == pytest.approx(library[policy]["returns"], abs=1e-9)
    if name != "gridworld":
        other = evaluate({"random": reference_policies(env)["random"]}, env, 20, seed + 1)
        assert policies["random"]["returns"] != pytest.approx(other.summary()["random"]["returns"])


@pytest.fixture
def in_process_cli(run_main):
    """Run ``python -m rl4eng.evaluate ARGS`` as ``main()`` in this process (see conftest.run_main)."""
    return lambda args: run_main(ev_cli.main, "rl4eng.evaluate", args)


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["env=nope"], "nope"),  # unknown env
        (["foo=1"], "foo"),  # unknown key
        (["eval.nope=1"], "nope"),  # unknown nested key
        (["eval.episodes=abc"], "eval.episodes"),  # wrong type
        (["eval.seed=1.5"], "eval.seed"),  # wrong type
        (["checkpoint={tmp}/nowhere/checkpoint.pt"], "nowhere/checkpoint.pt"),  # missing file
        (["checkpoint={tmp}/nowhere"], "nowhere"),  # missing run folder
        (["checkpoint={tmp}/garbage.pt"], "garbage.pt"),  # not a checkpoint
        (["env=gridworld", "eval.episodes=0"], "eval.episodes"),  # impossible value
        (["env=gridworld", "threads=0"], "threads"),  # impossible value
        (["env=battery", "env.capacity=-1"], "env.capacity"),  # env parameter out of range
        (["env=tank", "eval.start={{level:12.0}}"], "level=12.0 is out of range"),  # bad start
        (["env=battery", "eval.start={{level:2}}"], "'level' is not a state of the battery"),
        (["env=tank", "eval.start=2"], "eval.start=2 is invalid"),  # not a state
    ],
    ids=[
        "unknown-env",
        "unknown-key",
        "unknown-nested-key",
        "wrong-type",
        "float-seed",
        "missing-checkpoint",
        "missing-run-folder",
        "corrupt-checkpoint",
        "eval.episodes=0",
        "threads=0",
        "bad-env-parameter",
        "start-out-of-range",
        "start-unknown-state",
        "start-not-a-dict",
    ],
)
def test_bad_input_is_a_one_line_error(tmp_path, in_process_cli, capsys, args, named):
    (tmp_path / "garbage.pt").write_bytes(b"not a torch file")
    out = tmp_path / "run"
    args = [a.format(tmp=tmp_path) for a in args]
    assert in_process_cli([*args, f"hydra.run.dir={out}"]) == 2
    err = capsys.readouterr().err
    assert_one_line_error(err)
    assert named in err
    assert not (out / "results.json").exists()


@pytest.mark.slow
def test_policy_view_and_a_chosen_start(tmp_path, in_process_cli, capsys):
    out = tmp_path / "run"
    args = ["env=battery", "eval.episodes=5", "eval.policy_view=true", f"hydra.run.dir={out}"]
    assert in_process_cli([*args, "eval.start={charge:1.5,step_count:2}"]) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["plots"] == ["trajectories.png", "policy_view.png"]
    assert results["plots_start"] == {"charge": 1.5, "step_count": 2}
    for plot in results["plots"]:
        assert_png(out / plot)
    # The table is still the paired evaluation set's, not the chosen start's.
    env = make_env("battery")
    library = evaluate(reference_policies(env), env, 5, EVAL_SEED).summary()
    assert results["policies"]["rule"]["returns"] == pytest.approx(library["rule"]["returns"])
    # What the command printed is in its log file too.
    log = (out / "evaluate.log").read_text()
    assert "| `optimal` |" in log and f"results written to {out}" in log


@pytest.mark.slow
@pytest.mark.parametrize(
    "extra", ["env.measurement_noise_std=0.1", "env.inflow_disturbance_std=0.1"]
)
def test_tank_with_noise_is_evaluated_against_its_baselines(
    tmp_path, in_process_cli, capsys, extra
):
    out = tmp_path / "run"
    args = ["env=tank", extra, "eval.episodes=5", "eval.plots=false", f"hydra.run.dir={out}"]
    code = in_process_cli(args)
    assert "Traceback" not in capsys.readouterr().err
    assert code == 0
    results = json.loads((out / "results.json").read_text())
    assert {"pid", "pid_tuned", "random"} <= set(results["policies"])
    if "measurement_noise" in extra:
        # No exact optimum of a noisy measurement: `optimal` reads the true level, and says so.
        assert results["optimal_is_exact"] is False
        assert results["optimal_label"] == "optimal (oracle: reads the true level)"
        assert "`optimal` (oracle: reads the true level)" in (out / "comparison.md").read_text()
    else:
        # An inflow disturbance: the stochastic DP (quadrature over the disturbance) is exact.
        assert results["optimal_is_exact"] is True and results["optimal_label"] == "optimal"


# ------------------------------------------------------------------ rl4eng.stats
def _np_bootstrap(arrays, statistic, n, resamples=2000, seed=0, confidence=0.95):
    """The percentile bootstrap, written out: resample episode indices, quantiles of the stat."""
    index = np.random.default_rng(seed).integers(0, n, size=(resamples, n))
    values = statistic(*(a[index] for a in arrays))
    alpha = (1 - confidence) / 2
    return tuple(np.quantile(values, [alpha, 1 - alpha]))


def test_bootstrap_ci_covers_the_mean_and_matches_numpy():
    x = np.random.default_rng(1).normal(3.0, 2.0, size=60)
    lo, hi = bootstrap_ci(x)
    assert lo < x.mean() < hi
    assert (lo, hi) == pytest.approx(_np_bootstrap([x], lambda a: a.mean(-1), 60), rel=1e-12)
    # about +- 1.96 standard errors
    se = x.std() / np.sqrt(len(x))
    assert hi - lo == pytest.approx(2 * 1.96 * se, rel=0.15)
    # a narrower confidence gives an interval inside it
    lo50, hi50 = bootstrap_ci(x, confidence=0.5)
    assert lo < lo50 < x.mean() < hi50 < hi


def test_bootstrap_ci_is_deterministic_and_seeded():
    x = np.random.default_rng(2).exponential(size=30)
    assert bootstrap_ci(x) == bootstrap_ci(list(x)) == bootstrap_ci(x, seed=0)
    assert bootstrap_ci(x, seed=1) != bootstrap_ci(x)
    assert bootstrap_ci([4.0]) == (4.0, 4.0)
    with pytest.raises(ValueError):
        bootstrap_ci([])


def test_bootstrap_ci_paired_tuple_resamples_the_episodes_jointly():
    g = np.random.default_rng(3)
    common = g.normal(0.0, 5.0, size=40)  # start-to-start variation shared by both policies
    a = common + 1.0 + g.normal(0.0, 0.1, size=40)
    b = common

    def diff(x, y):
        return x.mean(-1) - y.mean(-1)

    lo, hi = bootstrap_ci((a, b), diff)
    assert (lo, hi) == pytest.approx(_np_bootstrap([a, b], diff, 40), rel=1e-12)
    assert lo < 1.0 < hi and hi - lo < 0.2  # pairing cancels the shared variation
    # resampled independently, the shared variation would swamp the difference
    ulo, uhi = bootstrap_ci(a)
    assert uhi - ulo > 5 * (hi - lo)


def test_interquartile_mean():
    assert interquartile_mean([1, 2, 3, 4, 5, 6, 7, 8]) == 4.5
    assert interquartile_mean([-100, 1, 2, 3, 4, 5, 6, 100]) == 3.5  # outliers ignored
    assert interquartile_mean([7.0]) == 7.0
    g = np.random.default_rng(4)
    for n in range(1, 14):
        x = g.normal(size=n)
        k = n // 4  # trim a quarter from each end (scipy.stats.trim_mean(x, 0.25))
        assert interquartile_mean(x) == pytest.approx(np.sort(x)[k : n - k].mean(), rel=1e-12)
    with pytest.raises(ValueError):
        interquartile_mean([])


def test_paired_win_probability_counts_ties_as_half():
    a = [1.0, 2.0, 3.0, 4.0, 5.0]
    b = [0.0, 2.0, 4.0, 4.0, 6.0]  # a wins once, ties twice, loses twice
    assert paired_win_probability(a, b) == pytest.approx(0.4)
    assert paired_win_probability(b, a) == pytest.approx(0.6)
    assert paired_win_probability(a, a) == 0.5
    # differences within tol are ties
    assert paired_win_probability([1.0 + 1e-12], [1.0]) == 0.5
    assert paired_win_probability([1.0 + 1e-3], [1.0], tol=1e-2) == 0.5
    g = np.random.default_rng(5)
    x, y = g.normal(size=50), g.normal(size=50)
    expected = np.mean(x > y)  # continuous: no ties
    assert paired_win_probability(x, y) == pytest.approx(expected)
    with pytest.raises(ValueError, match="equal shapes"):
        paired_win_probability([1.0, 2.0], [1.0])
