"""Smoke test of ``python -m rl4eng.bench speed --quick`` (no timing assertions: numbers only).

The benchmark's logic (time to target, PASS/FAIL) is tested on made-up numbers, and its
plain-Python reference classes are checked to simulate the same plants as the batched envs, so
that the speed-up it reports compares like with like.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from rl4eng import chapter
from rl4eng.bench import speed
from rl4eng.plants import make_env


@pytest.fixture(scope="module")
def quick_report(tmp_path_factory):
    """The JSON report and the printed table of one ``--quick`` run."""
    out = tmp_path_factory.mktemp("speed") / "speed.json"
    threads = torch.get_num_threads()
    from contextlib import redirect_stdout
    from io import StringIO

    printed = StringIO()
    with redirect_stdout(printed):
        status = speed.main(["--quick", "--out", str(out)])
    assert torch.get_num_threads() == threads, "the benchmark must restore torch's thread count"
    assert status == 0
    return json.loads(out.read_text()), printed.getvalue()


def _positive(value) -> bool:
    return isinstance(value, int | float) and math.isfinite(value) and value > 0


@pytest.mark.slow
def test_quick_report_has_every_env_row(quick_report):
    report, _ = quick_report
    rows = {(r["env"], r["batch_size"]): r for r in report["env_throughput"]}
    for case in speed.ENV_CASES:
        for batch_size in speed.QUICK_BATCH_SIZES:
            row = rows[(case.label, batch_size)]
            assert _positive(row["plant_steps_per_s"]) and _positive(row["plant_steps_per_s_cpu"])
            assert len(row["repeats_wall"]) == report["meta"]["repeats"]
    plain = {r["env"]: r for r in report["plain_python"]}
    ratios = {r["env"]: r for r in report["ratios"]}
    for case in speed.ENV_CASES:
        assert _positive(plain[case.label]["plant_steps_per_s"])
        assert ratios[case.label]["batch_size"] == max(speed.QUICK_BATCH_SIZES)
        assert _positive(ratios[case.label]["ratio"])


@pytest.mark.slow
def test_quick_report_has_every_training_row(quick_report):
    report, _ = quick_report
    rows = {(r["env"], r["algo"]): r for r in report["training"]}
    assert set(rows) == set(speed.default_pairs())
    for pair, row in rows.items():
        if pair not in speed.QUICK_PAIRS:
            assert row["status"] == "skipped"
            continue
        assert row["status"] == "ok", row
        for key in ("command_wall_s", "peak_rss_mb", "frames", "train_wall_s", "train_fps"):
            assert _positive(row[key]), key
        assert row["frames"] >= 2000 and row["periodic_evaluations"] >= 1
        assert row["target_score"] == speed.SCORE_TARGETS[pair]
        assert row["final_score"] is not None


@pytest.mark.slow
def test_quick_report_checks_every_target(quick_report):
    report, table = quick_report
    results = {t["result"] for t in report["targets"]}
    assert results <= {"PASS", "FAIL", "SKIP"}
    subjects = {t["subject"] for t in report["targets"]}
    assert {c.label for c in speed.ENV_CASES} <= subjects
    assert {f"{e} {a}" for e, a in speed.default_pairs()} <= subjects
    # --quick measures no batch of 65536: those targets are skipped, not failed
    for t in report["targets"]:
        if "65536" in t["target"]:
            assert t["result"] == "SKIP"
    for case in speed.ENV_CASES:
        assert f"| {case.label} |" in table
    assert "## Targets" in table and report["meta"]["load_start"] is not None
    # What --quick does not measure is one line of the table, not a SKIP row each
    assert "**SKIP**" not in table and "not run (see --pairs)" not in table
    skipped = sum(t["result"] == "SKIP" for t in report["targets"])
    assert f"{skipped} of {len(report['targets'])} targets not measured in this run" in table
    assert "Not run (choose with --pairs): " in table


def test_time_to_target_reads_the_first_point_at_the_target():
    history = [
        {"frames": 1000, "eval_return": -5.0, "eval_score": 0.5},
        {"frames": 2000, "eval_return": -1.0, "eval_score": 0.9999999},
        {"frames": 3000, "eval_return": -1.0, "eval_score": 1.0},
    ]
    hit = speed.time_to_target(history, frames=4000, wall_s=8.0, target=1.0)
    assert hit == {"frames": 2000, "score": 0.9999999, "seconds_estimated": 4.0}
    assert speed.time_to_target(history, frames=4000, wall_s=8.0, target=1.5) is None
    assert speed.time_to_target([{"frames": 5, "eval_return": 1.0}], 10, 1.0, 0.5) is None


def test_targets_pass_fail_and_skip_from_the_numbers():
    report = {
        "env_throughput": [
            {"env": "tank continuous", "batch_size": 65536, "plant_steps_per_s": 60e6},
            {"env": "battery", "batch_size": 65536, "plant_steps_per_s": 20e6},
        ],
        "plain_python": [
            {"env": "tank continuous", "plant_steps_per_s": 2e5},
            {"env": "battery", "plant_steps_per_s": 1e5},
        ],
        "training": [
            {
                "env": "battery",
                "algo": "dqn",
                "status": "ok",
                "target_score": 0.99,
                "final_score": 0.995,
                "command_wall_s": 12.0,
                "peak_rss_mb": 400.0,
                "train_fps": 150_000.0,
            },
            {
                "env": "tank",
                "algo": "ppo",
                "status": "ok",
                "target_score": 0.995,
                "final_score": 0.9,
                "command_wall_s": 12.0,
                "peak_rss_mb": 2000.0,
                "train_fps": 300_000.0,
            },
            {"env": "gridworld", "algo": "dqn", "status": "failed", "command_wall_s": 3.0},
            {"env": "gridworld", "algo": "ppo", "status": "skipped"},
        ],
    }
    got = {
        (t["subject"], t["target"].split(" ")[0]): t["result"] for t in speed.check_targets(report)
    }
    assert got[("tank continuous", "plant-steps/s")] == "PASS"
    assert got[("tank continuous", "speed-up")] == "PASS"  # 300x
    assert got[("battery", "plant-steps/s")] == "FAIL"
    assert got[("battery", "speed-up")] == "PASS"  # 200x
    assert got[("gridworld", "plant-steps/s")] == "SKIP"
    assert got[("battery dqn", "whole")] == "PASS"
    assert got[("battery dqn", "training")] == "FAIL"
    assert got[("tank ppo", "whole")] == "FAIL"  # fast, but short of its target score
    assert got[("tank ppo", "peak")] == "FAIL"
    assert got[("tank ppo", "training")] == "PASS"
    assert got[("gridworld dqn", "whole")] == "FAIL"  # the run failed
    assert got[("gridworld ppo", "whole")] == "SKIP"


def _run_reference(plant, actions):
    rewards = []
    for a in actions:
        rewards.append(float(plant.step(a)[1]))
    return rewards


def _run_env(env, actions):
    td = env.reset()
    rewards = []
    for a in actions:
        td["action"] = a
        data, td = env.step_and_maybe_reset(td)
        rewards.append(float(data["next", "reward"]))
    return rewards


@pytest.mark.skipif(
    not chapter.GYM_AVAILABLE, reason="the chapter's Gymnasium tank needs gymnasium"
)
def test_plain_python_references_simulate_the_same_plants():
    """Same start, same actions: the bench's plain-Python rows and its envs earn the same rewards."""
    assert [case.reference for case in speed.ENV_CASES] == [
        chapter.TankLevelGymEnv,
        chapter.ChapterTankLevelEnv,
        chapter.ChapterBatteryEnv,
        chapter.SimpleGridWorld,
    ]
    tank = make_env("tank", batch_size=1, seed=0)
    start = float(tank.reset()["level"])
    gym_tank = chapter.TankLevelGymEnv()
    gym_tank.reset(seed=0)
    gym_tank.level = start
    inflows = [0.0, 2.0, 1.0, 0.3, 1.7] * 4
    tank = make_env("tank", batch_size=1, seed=0)
    env_rewards = _run_env(tank, [torch.tensor([[f]]) for f in inflows])
    ref_rewards = _run_reference(gym_tank, [np.array([f], dtype=np.float32) for f in inflows])
    np.testing.assert_allclose(env_rewards, ref_rewards, rtol=1e-4, atol=1e-4)

    tank = make_env("tank", batch_size=1, seed=0, action_mode="discrete")
    start = float(tank.reset()["level"])
    chapter_tank = chapter.ChapterTankLevelEnv()
    chapter_tank.level = start
    tank = make_env("tank", batch_size=1, seed=0, action_mode="discrete")
    indices = [4, 0, 2, 3, 1] * 4
    np.testing.assert_allclose(
        _run_env(tank, [torch.tensor([i]) for i in indices]),
        _run_reference(chapter_tank, indices),
        rtol=1e-4,
        atol=1e-4,
    )

    battery = make_env("battery", batch_size=1, seed=0)
    start = float(battery.reset()["charge"])
    chapter_battery = chapter.ChapterBatteryEnv()
    chapter_battery.battery = start
    battery = make_env("battery", batch_size=1, seed=0)
    moves = [0, 0, 1, 2, 2, 2, 0, 1] * 3
    np.testing.assert_allclose(
        _run_env(battery, [torch.tensor([m]) for m in moves]),
        _run_reference(chapter_battery, moves),
        rtol=1e-5,
        atol=1e-6,
    )

    grid = make_env("gridworld", batch_size=1, seed=0)
    walk = [1, 1, 0, 0, 3, 0, 1, 1]  # ends in the goal
    assert _run_env(grid, [torch.tensor([a]) for a in walk]) == pytest.approx(
        _run_reference(chapter.SimpleGridWorld(), walk)
    )


def test_whole_command_budget_is_the_plants_and_a_pair_without_target_is_judged_on_time():
    def row(env, algo, wall, target=None, score=0.5):
        return {
            "env": env,
            "algo": algo,
            "status": "ok",
            "target_score": target,
            "final_score": score,
            "command_wall_s": wall,
            "peak_rss_mb": 400.0,
        }

    report = {
        "training": [
            row("tank_varying", "ppo", 38.0),  # no target here: its plant's 60 s
            row("tank_varying", "dqn", 61.0),
            row("tank", "qlearning", 25.0, target=0.99, score=0.995),  # the chapter's 20 s
            row("battery_market", "dqn", 30.0, target=0.8, score=0.71),  # fast, short of target
        ]
    }
    got = {
        t["subject"]: (t["target"], t["result"])
        for t in speed.check_targets(report)
        if t["target"].startswith("whole command")
    }
    assert got["tank_varying ppo"] == ("whole command <= 60.0 s", "PASS")
    assert got["tank_varying dqn"][1] == "FAIL"
    assert got["tank qlearning"] == ("whole command at its target quality <= 20.0 s", "FAIL")
    assert got["battery_market dqn"] == ("whole command at its target quality <= 60.0 s", "FAIL")


def test_the_bench_writes_its_tables_into_the_docs_from_a_saved_report(tmp_path, capsys):
    """`bench speed --from SPEED_JSON --docs DIR`: its tables between the page's markers only."""
    from conftest import assert_one_line_error

    from rl4eng.bench.docs import marker

    meta = {"quick": False, "date": "2026-12-21T12:00:00", "machine": "x86_64, 2 logical CPUs"}
    meta |= {"torch": "2.13.0", "torchrl": "0.15.0", "load_start": [1.0], "load_end": [1.0]}
    meta |= {"repeats": 7, "training_overrides": []}
    report = {
        "meta": meta,
        "training": [{"env": "tank", "algo": "ppo", "status": "skipped"}],
        "targets": [],
    }
    saved = tmp_path / "speed.json"
    saved.write_text(json.dumps(report))
    docs_dir = tmp_path / "docs"
    (docs_dir / "results").mkdir(parents=True)
    page = docs_dir / "results" / "speed.md"
    begin, end = marker("speed", None, False), marker("speed", None, True)
    page.write_text(f"# by hand\n\n{begin}\nold tables\n{end}\n\nafter\n")
    assert speed.main(["--from", str(saved), "--docs", str(docs_dir)]) == 0
    assert "docs: wrote" in capsys.readouterr().out
    text = page.read_text()
    assert text.startswith(f"# by hand\n\n{begin}\n") and text.endswith(f"{end}\n\nafter\n")
    block = text[text.index(begin) : text.index(end)]
    assert "old tables" not in block and "Speed benchmark (full), 2026-12-21T12:00:00" in block
    table = speed.format_table(report).split("\n", 1)[1].replace("\n## ", "\n### ").strip()
    assert table in block
    # not a report of this bench, or a page without its markers: one line, nothing written
    saved.write_text("{}")
    assert speed.main(["--from", str(saved), "--docs", str(docs_dir)]) == 2
    assert_one_line_error(capsys.readouterr().err, "is not the JSON report")
    page.write_text("# no markers\n")
    assert speed.main(["--from", str(tmp_path / "none.json"), "--docs", str(docs_dir)]) == 2
    assert_one_line_error(capsys.readouterr().err, "--no-docs")
    assert page.read_text() == "# no markers\n"


def test_the_seeds_rows_are_judged_against_twice_one_seed_and_written_in_their_own_part(tmp_path):
    from rl4eng.bench.docs import marker
    from rl4eng.bench.seeds import SEEDS_TARGET

    def row(env, one, many):
        return {
            "env": env,
            "algo": "ppo",
            "seeds": 5,
            "status": "ok",
            "one_seed_s": one,
            "seeds_s": many,
            "ratio": many / one,
            "together": True,
            "apart_s": None,
            "one_seed_score": 0.99,
            "mean_score": 0.98,
            "result": "PASS" if many / one <= SEEDS_TARGET else "FAIL",
        }

    report = {"seeds": [row("tank", 10.0, 10.0 * SEEDS_TARGET), row("battery", 10.0, 21.0)]}
    checks = {c["subject"]: c["result"] for c in speed.check_targets(report)}
    assert checks["tank ppo"] == "PASS" and checks["battery ppo"] == "FAIL"
    meta = {"quick": False, "date": "2026-12-21T12:00:00", "machine": "x86_64, 2 logical CPUs"}
    meta |= {"torch": "2.13.0", "torchrl": "0.15.0", "load_start": [1.0], "load_end": [1.0]}
    meta |= {"repeats": 7, "training_overrides": []}
    report |= {"meta": meta, "training": [], "targets": []}
    page = tmp_path / "results" / "speed.md"
    page.parent.mkdir()
    main = (marker("speed", None, False), marker("speed", None, True))
    part = (marker("speed", "seeds", False), marker("speed", "seeds", True))
    page.write_text(f"{main[0]}\nkept\n{main[1]}\n{part[0]}\nold\n{part[1]}\n")
    speed.render_docs(report, tmp_path)
    text = page.read_text()
    assert "kept" in text and "old" not in text  # the seeds alone leave the other tables
    seeds_part = text[text.index(part[0]) : text.index(part[1])]
    assert "| battery ppo | 10.0 | 21.0 | 2.10x | together |" in seeds_part
