"""``python -m rl4eng.bench speed``: plant-steps/s, training frames/s, time to target, memory.

::

    python -m rl4eng.bench speed                       # everything (about 2.5 min on 2 cores)
    python -m rl4eng.bench speed --out speed.json      # ... and the report as JSON
    python -m rl4eng.bench speed --quick               # smoke test: tiny sizes, ~15 s
    python -m rl4eng.bench speed --pairs tank:ppo,battery:dqn --no-env
    python -m rl4eng.bench speed device=cuda           # extra overrides go to every training run

What it measures
----------------
* **Env throughput**: plant-steps/s of each env (the tank in both action modes) through TorchRL's
  ``env.step_and_maybe_reset`` with a fixed action, at batch sizes 1, 64, 4096 and 65536, one
  torch thread, after a warm-up; the median of 7 repeats of about 0.3 s each (wall clock, and the
  thread's CPU time beside it, which other processes on a shared machine disturb less). Beside it,
  the same dynamics stepped by the chapter's plain-Python single-plant classes in a loop (copied
  below with their step logic; used by this benchmark only), and the speed-up at the largest batch.
* **Training**: every default (env, algo) pair as a subprocess ``python -m rl4eng.train env=E
  algo=A progress=false hydra.run.dir=TMP`` with the current defaults (``conf/env_algo/``): the
  wall time of the whole command (imports, baselines, training, final evaluation, plots), its
  peak resident set size (``os.wait4``), and from ``results.json`` the training frames/s
  (``train.frames / train.wall_s``, periodic evaluations included) and the time to target: the
  first periodic evaluation whose score reaches the pair's target (:data:`SCORE_TARGETS`); the
  loop records frames, not times, of its evaluations, so that time is *estimated* as
  ``wall_s * frames_at_target / frames``.
* **Targets** (:data:`TARGETS`, 2-core CPU), PASS/FAIL/SKIP from the measured numbers: plant-steps/s
  at batch 65536 >= 50 M (tank) and >= 30 M (battery, grid world); speed-up over the plain loop
  >= 100x; every default run <= 20 s start to finish with its final score at the target; >= 200k
  training frames/s for dqn and ppo on the battery and the tank; peak RSS <= 1.5 GB.

Exit status: 0 when every measured target passes (always with ``--quick``), 1 when one fails, 2
when a training run failed.

Run from a checkout, a full run (every pair, the env rows, the default batch sizes) writes its
tables into ``docs/results/speed.md`` (between the markers :mod:`rl4eng.bench.docs` describes);
``--docs DIR`` names another docs folder (and lets a partial or ``--quick`` run write there),
``--no-docs`` writes none, and ``--from SPEED_JSON`` re-renders them from a saved ``--out`` report.

Where the time goes, with the profiles' numbers and every variant tried:
``docs/experiments/2026-12-performance.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from rl4eng import chapter
from rl4eng.bench import docs
from rl4eng.bench.quality import TARGETS as QUALITY_TARGETS
from rl4eng.bench.seeds import SEEDS_TARGET, measure_seeds, train_command
from rl4eng.bench.seeds import format_rows as format_seed_rows
from rl4eng.io import atomic_write, open_no_follow
from rl4eng.outpaths import output_file_problem
from rl4eng.plants import get_plant

__all__ = [
    "BATCH_SIZES",
    "ENV_CASES",
    "TARGETS",
    "EnvCase",
    "check_targets",
    "default_pairs",
    "env_throughput",
    "format_table",
    "main",
    "plain_throughput",
    "time_to_target",
    "train_pair",
]

#: batch sizes of the env throughput table (``--quick``: the first two).
BATCH_SIZES = (1, 64, 4096, 65536)
QUICK_BATCH_SIZES = (1, 64)
#: pairs ``--quick`` trains (the cheapest default pair; ``--pairs`` chooses others).
QUICK_PAIRS = (("gridworld", "qlearning"),)
#: overrides of ``--quick``: budgets that finish in about a second per run.
QUICK_OVERRIDES = (
    "algo.total_frames=2000",
    "algo.eval_interval=1000",
    "eval.episodes=10",
    "periodic_eval_episodes=5",
    "eval.plots=false",
)
#: score at which each default (env, algo) pair counts as trained ("time to target"): the first
#: quality target each plant declares for it (a score, or the battery's share of the optimal
#: savings, which is its score since its reference policy is hold).
SCORE_TARGETS: dict[tuple[str, str], float] = {}
for _target in QUALITY_TARGETS:
    SCORE_TARGETS.setdefault((_target.env, _target.algo), _target.threshold)
# Scores equal to the optimum allow for floating point (the score is a ratio of mean returns).
_EPS = 1e-6


@dataclass(frozen=True)
class EnvCase:
    """One row group of the env throughput table.

    Attributes:
        label: the row label, e.g. ``"tank continuous"``.
        env: registry name of the env.
        params: env parameters (e.g. ``{"action_mode": "discrete"}``).
        action: the fixed action every plant takes at every step.
        reference: builds the chapter's plain-Python single plant (``None``: not available).
    """

    label: str
    env: str
    params: dict[str, Any]
    action: float | int
    reference: Callable[[], Any] | None


# ---------------------------------------------------------------------------- the plain loop
# The plain-Python reference: the chapter's own classes (rl4eng.chapter, verbatim), one plant
# stepped in a Python loop. The continuous tank is the chapter's Gymnasium class (needs gymnasium).


#: the env throughput rows: each env (the tank in both action modes) with a fixed action.
ENV_CASES: tuple[EnvCase, ...] = (
    EnvCase("tank continuous", "tank", {}, 1.0, chapter.TankLevelGymEnv),
    EnvCase("tank discrete", "tank", {"action_mode": "discrete"}, 2, chapter.ChapterTankLevelEnv),
    EnvCase("battery", "battery", {}, 2, chapter.ChapterBatteryEnv),
    EnvCase("gridworld", "gridworld", {}, 1, chapter.SimpleGridWorld),
)


# ---------------------------------------------------------------------------- measuring
def _load() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):  # not on Unix
        return None


def _median_rate(
    step_chunk: Callable[[int], None], per_step: int, *, repeats: int, seconds: float
) -> dict[str, Any]:
    """Steps/s of ``step_chunk(n)`` (``n`` steps of ``per_step`` plant-steps each).

    Warm-up, then a step count chosen from the warm-up rate so that one repeat lasts about
    ``seconds``; every repeat runs the same count. Wall-clock and this thread's CPU time are both
    kept: the CPU time is less disturbed by other processes on a shared machine.
    """
    n = 1
    warm_start = time.perf_counter()
    while True:  # warm-up, doubling until it lasts seconds / 2
        t0 = time.perf_counter()
        step_chunk(n)
        elapsed = time.perf_counter() - t0
        if elapsed >= seconds / 2 or time.perf_counter() - warm_start > 4 * seconds + 1:
            break
        n *= 2
    steps = max(1, math.ceil(n * seconds / max(elapsed, 1e-9)))
    wall, cpu = [], []
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.thread_time()
        step_chunk(steps)
        wall.append(steps * per_step / max(time.perf_counter() - w0, 1e-12))
        cpu.append(steps * per_step / max(time.thread_time() - c0, 1e-12))
    return {
        "steps_per_repeat": steps,
        "plant_steps_per_s": statistics.median(wall),
        "plant_steps_per_s_cpu": statistics.median(cpu),
        "repeats_wall": wall,
    }


def env_throughput(
    case: EnvCase, batch_size: int, *, repeats: int = 7, seconds: float = 0.3
) -> dict[str, Any]:
    """Plant-steps/s of ``case``'s env through ``env.step_and_maybe_reset`` at ``batch_size``.

    Runs in the calling thread with torch's current thread count (the benchmark sets 1). Every
    plant takes ``case.action`` at every step; finished episodes are reset as in a collector.

    Args:
        case: the env and its fixed action.
        batch_size: plants stepped together.
        repeats: timed repeats (the median is reported).
        seconds: about how long one repeat lasts.

    Returns:
        ``{"env", "batch_size", "plant_steps_per_s", "plant_steps_per_s_cpu", ...}``.
    """
    import torch

    from rl4eng.plants import make_env

    env = make_env(case.env, batch_size=batch_size, seed=0, **case.params)
    if env.discrete_actions:
        action = torch.full(env.batch_size, int(case.action), dtype=torch.int64)
    else:
        action = torch.full((*env.batch_size, 1), float(case.action))
    carry = env.reset()
    carry["action"] = action

    def chunk(n: int) -> None:
        nonlocal carry
        for _ in range(n):
            _, carry = env.step_and_maybe_reset(carry)
            carry["action"] = action

    result = _median_rate(chunk, batch_size, repeats=repeats, seconds=seconds)
    return {"env": case.label, "batch_size": batch_size, **result}


def plain_throughput(
    case: EnvCase, *, repeats: int = 7, seconds: float = 0.3
) -> dict[str, Any] | None:
    """Plant-steps/s of the chapter's plain-Python class of ``case``, one plant in a loop.

    The loop steps with ``case.action`` and resets the plant when its episode ends or after our
    env's step cap (``max_steps``: the chapter's grid world has none, so a fixed walk into a wall
    would never end), like :func:`env_throughput` does for the batched env. ``None`` where the
    chapter's class is not available (its Gymnasium tank without gymnasium).
    """
    if case.reference is None:
        return None
    from rl4eng.plants import make_env

    cap = make_env(case.env, batch_size=1, **case.params).max_steps
    np.random.seed(0)  # noqa: NPY002 (the chapter's classes draw from the global generator)
    with warnings.catch_warnings():  # the chapter's float64 Box bounds: gymnasium warns, as there
        warnings.simplefilter("ignore", UserWarning)
        plant = case.reference()
    continuous = chapter.GYM_AVAILABLE and isinstance(plant, chapter.TankLevelGymEnv)
    if continuous:
        plant.reset(seed=0)
    else:
        plant.reset()
    action = np.array([case.action], dtype=np.float32) if continuous else int(case.action)
    steps = 0

    def chunk(n: int) -> None:
        nonlocal steps
        step, reset = plant.step, plant.reset
        for _ in range(n):
            out = step(action)
            steps += 1
            if out[2] or (continuous and out[3]) or steps >= cap:
                reset()
                steps = 0

    result = _median_rate(chunk, 1, repeats=repeats, seconds=seconds)
    return {"env": case.label, "batch_size": 1, "implementation": "plain python", **result}


# ---------------------------------------------------------------------------- training runs
def default_pairs() -> list[tuple[str, str]]:
    """Every (env, algo) pair of the registries whose actions agree (``rl4eng.agents.fits``):
    what ``python -m rl4eng.train`` can run."""
    from rl4eng.agents import AGENTS, fits
    from rl4eng.plants import PLANTS

    return [(env, algo) for env in PLANTS for algo in AGENTS if fits(algo, env)]


def time_to_target(
    history: Sequence[dict[str, Any]], frames: int, wall_s: float, target: float
) -> dict[str, Any] | None:
    """When the periodic evaluation score first reached ``target``, or ``None`` if it never did.

    The training loop records the frame count of each periodic evaluation, not its time, so the
    time is estimated as ``wall_s * frames_at_target / frames`` (training at a steady rate).

    Args:
        history: the ``history`` of ``results.json`` (points with ``frames``, ``eval_score``).
        frames: frames of the whole training (``train.frames``).
        wall_s: wall time of the whole training (``train.wall_s``).
        target: the score to reach.
    """
    for point in history:
        score = point.get("eval_score")
        if score is not None and math.isfinite(score) and score >= target - _EPS:
            at = int(point["frames"])
            return {
                "frames": at,
                "score": float(score),
                "seconds_estimated": wall_s * at / frames if frames > 0 else None,
            }
    return None


def _wait_with_usage(proc: subprocess.Popen, timeout: float) -> tuple[int, float | None]:
    """Wait for ``proc``; return its exit status and its peak resident set size in MB."""
    killer = threading.Timer(timeout, proc.kill)
    killer.start()
    try:
        if hasattr(os, "wait4"):
            # The rusage of this child alone (RUSAGE_CHILDREN would be the max over all children).
            _, status, usage = os.wait4(proc.pid, 0)
            proc.returncode = os.waitstatus_to_exitcode(status)
            scale = 1.0 / 2**20 if sys.platform == "darwin" else 1.0 / 1024  # bytes vs KiB
            return proc.returncode, usage.ru_maxrss * scale
        return proc.wait(), None
    finally:
        killer.cancel()


def train_pair(
    env: str,
    algo: str,
    run_dir: Path,
    *,
    overrides: Sequence[str] = (),
    timeout: float = 1800.0,
) -> dict[str, Any]:
    """Run ``python -m rl4eng.train env=E algo=A`` with its defaults and measure it.

    Args:
        env: the plant.
        algo: the algorithm.
        run_dir: the run folder (``hydra.run.dir``); the command's output goes to ``train.log``.
        overrides: extra Hydra overrides (``--quick`` budgets, ``device=...``).
        timeout: seconds after which the run is killed.

    Returns:
        The wall time of the whole command (imports included), its peak RSS, the training
        frames/s and time to target read from ``results.json``, and the final score.
    """
    run_dir.mkdir(parents=True, exist_ok=True)
    cmd = train_command(env, algo, run_dir, overrides)
    row: dict[str, Any] = {"env": env, "algo": algo, "command": " ".join(["python", *cmd[1:]])}
    log_path = run_dir / "train.log"
    with open_no_follow(log_path, "wb") as log:
        start = time.perf_counter()
        proc = subprocess.Popen(
            cmd, stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ, RL_WARNINGS="False")
        )
        rc, rss_mb = _wait_with_usage(proc, timeout)
        row["command_wall_s"] = time.perf_counter() - start
    row["exit_status"] = rc
    row["peak_rss_mb"] = rss_mb
    results_path = run_dir / "results.json"
    if rc != 0 or not results_path.is_file():
        tail = log_path.read_text(errors="replace").strip().splitlines()[-3:]
        row["status"] = "failed"
        row["error"] = " | ".join(tail) or f"exit status {rc}"
        return row
    results = json.loads(results_path.read_text())
    train = results["train"]
    frames, wall_s = int(train["frames"]), float(train["wall_s"])
    policy = results["policies"][results["algo"]]
    target = SCORE_TARGETS.get((env, algo))
    row.update(
        status="ok",
        action_mode=results.get("env_params", {}).get("action_mode"),
        frames=frames,
        train_wall_s=wall_s,
        train_fps=frames / wall_s if wall_s > 0 else None,
        final_score=policy.get("score"),
        target_score=target,
        periodic_evaluations=len(results.get("history", [])),
        at_target=(
            None
            if target is None
            else time_to_target(results.get("history", []), frames, wall_s, target)
        ),
    )
    savings = policy.get("metrics", {}).get("optimal_savings_share")
    if savings is not None:
        row["final_optimal_savings_share"] = savings
    return row


def _ratios(report: dict[str, Any]) -> list[dict[str, Any]]:
    """Speed-up of the batched env at its largest measured batch over the plain-Python loop."""
    ratios = []
    plain = {r["env"]: r["plant_steps_per_s"] for r in report.get("plain_python", [])}
    for case in ENV_CASES:
        rows = [r for r in report.get("env_throughput", []) if r["env"] == case.label]
        if not rows or not plain.get(case.label):
            continue
        top = max(rows, key=lambda r: r["batch_size"])
        ratios.append(
            {
                "env": case.label,
                "batch_size": top["batch_size"],
                "ratio": top["plant_steps_per_s"] / plain[case.label],
            }
        )
    return ratios


# ---------------------------------------------------------------------------- targets
@dataclass(frozen=True)
class SpeedTarget:
    """One speed target.

    Attributes:
        name: what is measured, as the table shows it.
        threshold: the bound.
        unit: unit of the measured value.
        higher_is_better: ``True`` for ``>=`` targets, ``False`` for ``<=``.
    """

    name: str
    threshold: float
    unit: str
    higher_is_better: bool = True

    def check(self, value: float | None) -> str:
        """``PASS``, ``FAIL`` or ``SKIP`` (not measured) for ``value``."""
        if value is None or not math.isfinite(value):
            return "SKIP"
        ok = value >= self.threshold if self.higher_is_better else value <= self.threshold
        return "PASS" if ok else "FAIL"


#: the issue's targets (2-core CPU).
TARGETS = {
    "env_tank": SpeedTarget("plant-steps/s at batch 65536, 1 thread", 50e6, "steps/s"),
    "env_other": SpeedTarget("plant-steps/s at batch 65536, 1 thread", 30e6, "steps/s"),
    "ratio": SpeedTarget("speed-up at batch 65536 over the plain-Python loop", 100.0, "x"),
    "wall": SpeedTarget("whole command at its target quality", 20.0, "s", False),
    "fps": SpeedTarget("training frames/s collected", 200_000.0, "frames/s"),
    "rss": SpeedTarget("peak resident set size", 1536.0, "MB", False),
    "seeds": SpeedTarget(
        "N seeds in one process / one seed, whole commands", SEEDS_TARGET, "x", False
    ),
}
#: the pairs the training throughput target applies to.
FPS_PAIRS = {("battery", "dqn"), ("battery", "ppo"), ("tank", "dqn"), ("tank", "ppo")}
TARGET_BATCH = 65536


def check_targets(report: dict[str, Any]) -> list[dict[str, Any]]:
    """PASS/FAIL/SKIP of every target from the measured numbers of ``report``.

    A target whose number was not measured (``--quick``, ``--no-train``, a failed run) is
    ``SKIP``; a run that failed makes its targets ``FAIL``.
    """
    checks = []

    def add(
        subject: str,
        key: str,
        value: float | None,
        note: str = "",
        result: str = "",
        target: SpeedTarget | None = None,
    ) -> None:
        target = target or TARGETS[key]
        sign = ">=" if target.higher_is_better else "<="
        checks.append(
            {
                "subject": subject,
                "target": f"{target.name} {sign} {_fmt(target.threshold)} {target.unit}",
                "measured": value,
                "unit": target.unit,
                "result": result or target.check(value),
                "note": note,
            }
        )

    rates = {
        (r["env"], r["batch_size"]): r["plant_steps_per_s"]
        for r in report.get("env_throughput", [])
    }
    plain = {r["env"]: r["plant_steps_per_s"] for r in report.get("plain_python", [])}
    for case in ENV_CASES:
        rate = rates.get((case.label, TARGET_BATCH))
        add(case.label, "env_tank" if case.env == "tank" else "env_other", rate)
        ratio = rate / plain[case.label] if rate is not None and plain.get(case.label) else None
        add(case.label, "ratio", ratio)
    for row in report.get("training", []):
        subject = f"{row['env']} {row['algo']}"
        if row.get("status") == "skipped":
            for key in ("wall", "rss"):
                add(subject, key, None, "not run")
            if (row["env"], row["algo"]) in FPS_PAIRS:
                add(subject, "fps", None, "not run")
            continue
        failed = row.get("status") != "ok"
        target = row.get("target_score")
        score = row.get("final_score")
        reached = not failed and target is not None and score is not None and score >= target - _EPS
        note = (
            "run failed" if failed else (f"final score {_fmt(score)}" if score is not None else "")
        )
        if not failed and target is not None and not reached:
            note += f" < target {_fmt(target)}"
        # The whole command within its plant's budget, at the pair's target quality where the
        # pair has one (python -m rl4eng.bench quality); the time alone where it has none.
        wall_target = dataclasses.replace(
            TARGETS["wall"],
            name=TARGETS["wall"].name if target is not None else "whole command",
            threshold=get_plant(row["env"]).command_budget_s,
        )
        if target is None and not failed:
            note += " (no quality target for this pair)"
        bad = failed or (target is not None and not reached)
        wall = row.get("command_wall_s")
        add(subject, "wall", wall, note, "FAIL" if bad else "", wall_target)
        add(subject, "rss", row.get("peak_rss_mb"), "", "FAIL" if failed else "")
        if (row["env"], row["algo"]) in FPS_PAIRS:
            add(subject, "fps", row.get("train_fps"), "", "FAIL" if failed else "")
    for row in report.get("seeds", []):
        failed = row.get("status") != "ok"
        note = (
            "run failed"
            if failed
            else (f"{row['seeds']} seeds {'together' if row['together'] else 'one after another'}")
        )
        subject = f"{row['env']} {row['algo']}"
        add(subject, "seeds", row.get("ratio"), note, "FAIL" if failed else "")
    return checks


# ---------------------------------------------------------------------------- the table
def _fmt(value: Any) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        if not math.isfinite(value):
            return str(value)
        if abs(value) >= 1e6:
            return f"{value / 1e6:,.1f}M"
        if abs(value) >= 1000:
            return f"{value:,.0f}"
        if abs(value) >= 10:
            return f"{value:.1f}"
        return f"{value:.3g}"
    return str(value)


def format_table(report: dict[str, Any]) -> str:
    """The report as markdown tables: env throughput, training, targets."""
    meta = report["meta"]
    lines = [
        f"# Speed benchmark ({'quick' if meta['quick'] else 'full'}), {meta['date']}",
        "",
        f"{meta['machine']}; torch {meta['torch']}, torchrl {meta['torchrl']}; load average "
        f"(1, 5, 15 min) {meta['load_start']} at the start, {meta['load_end']} at the end",
        "",
    ]
    if report.get("env_throughput"):
        lines += [
            "## Env throughput: plant-steps/s through `env.step_and_maybe_reset`, 1 thread",
            "",
            f"Fixed action, median of {meta['repeats']} repeats (wall clock; CPU-time rate in "
            "brackets). Plain Python: the chapter's single-plant class in a loop.",
            "",
        ]
        sizes = sorted({r["batch_size"] for r in report["env_throughput"]})
        ratio_at = max(sizes)
        header = ["env", *(f"batch {b}" for b in sizes), "plain Python", f"x at {ratio_at}"]
        lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        plain = {r["env"]: r for r in report.get("plain_python", [])}
        for case in ENV_CASES:
            rows = {r["batch_size"]: r for r in report["env_throughput"] if r["env"] == case.label}
            if not rows:
                continue
            cells = [case.label]
            for b in sizes:
                r = rows.get(b)
                cells.append(
                    "–"
                    if r is None
                    else f"{_fmt(r['plant_steps_per_s'])} ({_fmt(r['plant_steps_per_s_cpu'])})"
                )
            p = plain.get(case.label)
            cells.append("–" if p is None else _fmt(p["plant_steps_per_s"]))
            top = rows.get(ratio_at)
            ratio = top["plant_steps_per_s"] / p["plant_steps_per_s"] if top and p else None
            cells.append(
                "–" if ratio is None else (f"{ratio:,.0f}x" if ratio >= 10 else f"{ratio:.2g}x")
            )
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    if report.get("training"):
        lines += [
            "## Training: `python -m rl4eng.train env=E algo=A` with the current defaults",
            "",
            "Command: wall time of the whole subprocess (imports, baselines, training, final "
            "evaluation, plots). Train fps: frames / training wall time (periodic evaluations "
            "included). To target: the first periodic evaluation at the target score; its time "
            "is estimated as train wall s x frames at target / frames.",
            "",
            "| env | algo | frames | train s | train fps | target | to target (frames, ~s) "
            "| final score | command s | peak RSS MB |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        skipped = [
            f"{r['env']} {r['algo']}" for r in report["training"] if r.get("status") == "skipped"
        ]
        for row in report["training"]:
            if row.get("status") == "skipped":
                continue
            if row.get("status") != "ok":
                lines.append(f"| {row['env']} | {row['algo']} | failed: {row.get('error')} |")
                continue
            at = row.get("at_target")
            reached = (
                "not reached"
                if at is None
                else (f"{at['frames']:,}, {_fmt(at['seconds_estimated'])}")
            )
            lines.append(
                f"| {row['env']} | {row['algo']} | {row['frames']:,} | {_fmt(row['train_wall_s'])} "
                f"| {_fmt(row['train_fps'])} | {_fmt(row['target_score'])} | {reached} "
                f"| {_fmt(row['final_score'])} | {_fmt(row['command_wall_s'])} "
                f"| {_fmt(row['peak_rss_mb'])} |"
            )
        lines.append("")
        if skipped:  # one line, not a row each
            lines += [f"Not run (choose with --pairs): {', '.join(skipped)}.", ""]
    lines += format_seed_rows(report.get("seeds", []))
    if report.get("targets"):
        lines += ["## Targets", "", "| subject | target | measured | result | note |"]
        lines.append("|---|---|---|---|---|")
        measured = [t for t in report["targets"] if t["result"] != "SKIP"]
        for t in measured:
            lines.append(
                f"| {t['subject']} | {t['target']} | {_fmt(t['measured'])} | **{t['result']}** "
                f"| {t['note']} |"
            )
        lines.append("")
        unmeasured = len(report["targets"]) - len(measured)
        if unmeasured:  # one line, not thirty SKIP rows (they stay in the JSON report)
            lines += [
                f"{unmeasured} of {len(report['targets'])} targets not measured in this run "
                "(SKIP in the JSON report): "
                + (
                    "--quick measures no batch of "
                    f"{TARGET_BATCH} and trains only {', '.join(f'{e} {a}' for e, a in QUICK_PAIRS)}."
                    if meta["quick"]
                    else "their sizes or pairs were not run."
                ),
                "",
            ]
    return "\n".join(lines)


# ---------------------------------------------------------------------------- command line
def _parse_pairs(text: str) -> list[tuple[str, str]]:
    if text == "all":
        return default_pairs()
    if text == "none":
        return []
    pairs = []
    for item in text.split(","):
        env, sep, algo = item.strip().partition(":")
        if not sep or not env or not algo:
            raise argparse.ArgumentTypeError(f"{item!r} is not env:algo (e.g. battery:dqn)")
        pairs.append((env, algo))
    return pairs


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m rl4eng.bench speed",
        description="Env plant-steps/s (batched TorchRL env vs the chapter's plain-Python loop), "
        "training frames/s, time to target and peak memory of every default training run, and "
        "the speed targets with PASS/FAIL.",
    )
    parser.add_argument("--out", type=Path, help="write the report as JSON to this file")
    parser.add_argument(
        "--quick",
        action="store_true",
        help="smoke test: batch sizes 1 and 64, 2 short repeats, one tiny training run",
    )
    parser.add_argument(
        "--pairs",
        type=_parse_pairs,
        help="training runs: 'all' (default), 'none', or env:algo,... "
        f"(--quick default: {','.join(f'{e}:{a}' for e, a in QUICK_PAIRS)})",
    )
    parser.add_argument(
        "--batch-sizes",
        type=lambda s: [int(x) for x in s.split(",")],
        help=f"env batch sizes (default {','.join(map(str, BATCH_SIZES))})",
    )
    parser.add_argument("--repeats", type=int, help="timed repeats per env row (default 7)")
    parser.add_argument("--keep", type=Path, help="keep the training run folders under this folder")
    parser.add_argument("--no-env", action="store_true", help="skip the env throughput rows")
    parser.add_argument(
        "--timeout", type=float, default=1800.0, help="seconds before a training run is killed"
    )
    parser.add_argument(
        "--seeds",
        type=int,
        default=0,
        metavar="N",
        help="also time N seeds in one process (seeds=[0..N-1]) against one seed, for each pair "
        "of --pairs (default 0: not measured)",
    )
    parser.add_argument(
        "--seeds-pairs",
        type=_parse_pairs,
        help="the pairs of the seeds rows: 'all', or env:algo,... (default: those of --pairs)",
    )
    parser.add_argument(
        "--seeds-repeats", type=int, default=1, help="interleaved repeats of the seeds rows"
    )
    parser.add_argument(
        "--seeds-apart",
        action="store_true",
        help="the seeds rows also time the N seeds one after another (stack_seeds=false)",
    )
    parser.add_argument("overrides", nargs="*", help="extra Hydra overrides for every training run")
    docs.add_arguments(parser, "speed", PAGE, source="SPEED_JSON")
    return parser


#: the page of the docs folder the tables go to.
PAGE = "results/speed.md"


def render_docs(report: dict[str, Any], docs_dir: Path) -> list[Path]:
    """Write the report's tables (:func:`format_table`) between the markers of the speed page:
    the seeds rows (``--seeds N``) in their own part, ``speed (seeds)``, the rest in ``speed``
    (each only when this run measured it, so a run of the seeds rows alone keeps the others).

    Raises:
        docs.DocsError: the page or its markers are missing.
    """
    meta = report["meta"]
    seeds = report.get("seeds", [])
    title, body = format_table({**report, "seeds": []}).split("\n", 1)
    note = (
        f"_Generated by `python -m rl4eng.bench speed` ({title.removeprefix('# ')}). Re-render "
        "from its JSON with `python -m rl4eng.bench speed --from SPEED_JSON`._"
    )
    blocks = []
    measured = report.get("env_throughput") or any(
        r.get("status") != "skipped" for r in report.get("training", [])
    )
    if measured or not seeds:  # a run of the seeds rows alone keeps the other tables
        lines = [note, body.replace("\n## ", "\n### ").rstrip("\n")]
        if meta.get("training_overrides"):
            lines.append(f"\nTraining overrides: `{' '.join(meta['training_overrides'])}`.")
        blocks.append(("speed", None, "\n".join(lines)))
    if seeds:
        table = "\n".join(format_seed_rows(seeds)).replace("## ", "### ", 1).rstrip("\n")
        blocks.append(("speed", "seeds", f"{note}\n\n{table}"))
    return docs.write_blocks({docs_dir / PAGE: blocks})


@dataclass
class _Settings:
    batch_sizes: list[int]
    repeats: int
    seconds: float
    pairs: list[tuple[str, str]]
    overrides: list[str] = field(default_factory=list)


def _new_report(settings: _Settings, quick: bool) -> dict[str, Any]:
    import tensordict
    import torch
    import torchrl

    machine = f"{platform.machine()} {platform.processor() or ''}".strip()
    return {
        "meta": {
            "date": datetime.now().isoformat(timespec="seconds"),
            "quick": quick,
            "machine": f"{machine}, {os.cpu_count()} logical CPUs, {platform.system()}",
            "python": platform.python_version(),
            "torch": torch.__version__,
            "torchrl": torchrl.__version__,
            "tensordict": tensordict.__version__,
            "env_threads": 1,
            "repeats": settings.repeats,
            "seconds_per_repeat": settings.seconds,
            "training_overrides": settings.overrides,
            "load_start": _load(),
        },
        "env_throughput": [],
        "plain_python": [],
        "ratios": [],
        "training": [],
    }


def _measure_envs(settings: _Settings, report: dict[str, Any]) -> None:
    """The env throughput rows, the plain-Python rows and the speed-ups, on one torch thread."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for case in ENV_CASES:
            plain = plain_throughput(case, repeats=settings.repeats, seconds=settings.seconds)
            if plain is None:
                print(f"{case.label:16s} plain Python    n/a (the chapter's class needs gymnasium)")
            else:
                report["plain_python"].append(plain)
                rate = _fmt(plain["plant_steps_per_s"])
                print(f"{case.label:16s} plain Python    {rate:>9s} steps/s", flush=True)
            for batch_size in settings.batch_sizes:
                row = env_throughput(
                    case, batch_size, repeats=settings.repeats, seconds=settings.seconds
                )
                report["env_throughput"].append(row)
                rate = _fmt(row["plant_steps_per_s"])
                print(
                    f"{case.label:16s} batch {batch_size:<9d} {rate:>9s} plant-steps/s", flush=True
                )
    finally:
        torch.set_num_threads(threads)  # the caller's setting (e.g. a test session's)
    report["ratios"] = _ratios(report)


def _measure_training(
    settings: _Settings, report: dict[str, Any], root: Path, timeout: float
) -> None:
    """One row per default pair: measured if chosen, else ``skipped``."""
    chosen = set(settings.pairs)
    for env, algo in default_pairs():
        if (env, algo) not in chosen:
            report["training"].append({"env": env, "algo": algo, "status": "skipped"})
            continue
        print(f"training {env} {algo} ...", flush=True)
        row = train_pair(
            env, algo, root / f"{env}_{algo}", overrides=settings.overrides, timeout=timeout
        )
        report["training"].append(row)
        if row["status"] == "ok":
            print(
                f"  {_fmt(row['command_wall_s'])} s, {_fmt(row['train_fps'])} frames/s, final "
                f"score {_fmt(row['final_score'])}, peak RSS {_fmt(row['peak_rss_mb'])} MB",
                flush=True,
            )
        else:
            print(f"  {row['status']}: {row.get('error')}", flush=True)


def _measure_seeds(args, settings: _Settings, report: dict[str, Any], root: Path) -> None:
    """The seeds rows (``--seeds N``) for the chosen pairs."""
    if args.seeds > 0:
        report["seeds"] = measure_seeds(
            settings.pairs if args.seeds_pairs is None else args.seeds_pairs,
            root / "seeds",
            seeds=args.seeds,
            repeats=args.seeds_repeats,
            overrides=settings.overrides,
            timeout=args.timeout,
            apart=args.seeds_apart,
        )


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m rl4eng.bench speed``; returns the exit status.

    Exit status: 0 when every measured target passes (always with ``--quick``, whose sizes are
    far too small), 1 when one fails, 2 when a training run failed.
    """
    parser = _parser()
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    if args.repeats is not None and args.repeats < 1:
        parser.error(f"--repeats={args.repeats} is invalid: it must be >= 1")
    if args.seeds < 0 or args.seeds_repeats < 1:
        parser.error("--seeds must be >= 0 and --seeds-repeats >= 1")
    if args.out is not None and (problem := output_file_problem(args.out)) is not None:
        # Checked before the minutes of measuring, which a failed write at the end would lose.
        print(f"rl4eng: error: {problem}", file=sys.stderr)
        return 2
    quick = args.quick
    settings = _Settings(
        batch_sizes=args.batch_sizes or list(QUICK_BATCH_SIZES if quick else BATCH_SIZES),
        repeats=args.repeats or (2 if quick else 7),
        seconds=0.02 if quick else 0.3,
        pairs=(
            args.pairs
            if args.pairs is not None
            else (list(QUICK_PAIRS) if quick else default_pairs())
        ),
        overrides=[*(QUICK_OVERRIDES if quick else ()), *args.overrides],
    )
    if any(b < 1 for b in settings.batch_sizes):
        parser.error("--batch-sizes must be positive")
    known = default_pairs()
    for env, algo in settings.pairs:
        if (env, algo) not in known:
            choices = ", ".join(f"{e}:{a}" for e, a in known)
            parser.error(f"--pairs: unknown pair {env}:{algo}; choose among {choices}")
    # Only a full run replaces the page's tables unless --docs names the folder.
    partial = quick or args.no_env or args.pairs is not None or args.batch_sizes is not None
    docs_dir = docs.docs_dir(args, PAGE, smoke=partial)
    try:  # the page is checked before any work, not after minutes of measuring
        if docs_dir is not None:
            parts = [("speed", None)] + ([("speed", "seeds")] if args.seeds else [])
            docs.check_pages({docs_dir / PAGE: parts})
        if args.from_dir is not None:
            return _render_from(args.from_dir, docs_dir)
    except docs.DocsError as exc:
        print(f"rl4eng: error: {exc}", file=sys.stderr)
        return 2

    report = _new_report(settings, quick)
    if not args.no_env:
        _measure_envs(settings, report)
    if args.keep is not None:
        _measure_training(settings, report, args.keep, args.timeout)
        _measure_seeds(args, settings, report, args.keep)
    else:
        with tempfile.TemporaryDirectory(prefix="rl4eng_speed_") as tmp:
            _measure_training(settings, report, Path(tmp), args.timeout)
            _measure_seeds(args, settings, report, Path(tmp))
    report["meta"]["load_end"] = _load()
    report["targets"] = check_targets(report)
    table = format_table(report)
    print()
    print(table)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(args.out, json.dumps(report, indent=2) + "\n")
        print(f"wrote {args.out}")
    if docs_dir is not None:
        try:
            print(f"docs: wrote {', '.join(str(p) for p in render_docs(report, docs_dir))}")
        except docs.DocsError as exc:
            print(f"rl4eng: error: {exc}", file=sys.stderr)
            return 2
    else:
        print("docs: not written (--docs DIR writes them)")
    if any(r.get("status") == "failed" for r in [*report["training"], *report.get("seeds", [])]):
        return 2
    if not quick and any(t["result"] == "FAIL" for t in report["targets"]):
        return 1
    return 0


def _render_from(path: Path, docs_dir: Path | None) -> int:
    """``--from SPEED_JSON``: the page rendered from a saved report, nothing measured again."""
    try:
        report = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        report = exc
    if not isinstance(report, dict) or not {"meta", "targets"} <= report.keys():
        raise docs.DocsError(
            f"{path} is not the JSON report of `python -m rl4eng.bench speed --out FILE` "
            "(unreadable, or without its meta and targets): --from names such a file"
        )
    if docs_dir is None:
        raise docs.DocsError(
            "--from renders the docs, but none are to be written: give --docs DIR (or run from "
            f"the project's folder, which holds docs/{PAGE})"
        )
    print(f"docs: wrote {', '.join(str(p) for p in render_docs(report, docs_dir))} from {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
