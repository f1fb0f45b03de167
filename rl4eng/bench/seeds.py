"""The seeds rows of ``python -m rl4eng.bench speed --seeds 5``: N seeds in one process vs one.

For each chosen pair, two whole commands side by side, interleaved (one seed, then N seeds, then
one seed again ... ``--seeds-repeats`` times each), on the same machine::

    python -m rl4eng.train env=E algo=A seed=0 progress=false
    python -m rl4eng.train env=E algo=A 'seeds=[0,1,...,N-1]' progress=false

The second trains the seeds together where the agent stacks (:mod:`rl4eng.run.stacked`: PPO,
DQN), else one after another in the process (tabular Q-learning, the market's plan model). The
row has the median wall time of each command, their ratio (the target: N seeds in at most twice
the time of one, :data:`SEEDS_TARGET`), the mode the seeds trained in, and the final scores: the
one seed's and the N seeds' mean, so that a speed-up that cost quality shows.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rl4eng.io import open_no_follow

__all__ = ["SEEDS_TARGET", "format_rows", "measure_seeds", "train_command"]

#: N seeds in one process take at most this many times one seed's whole command.
SEEDS_TARGET = 2.0


def train_command(env: str, algo: str, folder: Path, overrides: Sequence[str] = ()) -> list[str]:
    """``python -m rl4eng.train env=E algo=A`` into ``folder``, no progress bar, ``overrides``."""
    return [
        sys.executable,
        "-m",
        "rl4eng.train",
        f"env={env}",
        f"algo={algo}",
        "progress=false",
        f"hydra.run.dir={folder.resolve()}",
        *overrides,
    ]


def _command(
    env: str, algo: str, folder: Path, seeds: int | None, overrides: Sequence[str], *, apart=False
) -> list[str]:
    """The ``train`` command of one seed (``seeds=None``) or of ``seeds`` seeds (``apart``: one
    after another, ``stack_seeds=false``)."""
    chosen = ["seed=0"] if seeds is None else [f"seeds=[{','.join(map(str, range(seeds)))}]"]
    if apart:
        chosen.append("stack_seeds=false")
    return train_command(env, algo, folder, [*chosen, *overrides])


def _timed(cmd: list[str], folder: Path, timeout: float) -> tuple[int, float, str]:
    """Run ``cmd``; its exit status (-9 when killed at ``timeout``), wall seconds and output."""
    folder.mkdir(parents=True, exist_ok=True)
    log_path = folder.parent / f"{folder.name}.log"
    with open_no_follow(log_path, "wb") as log:
        start = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        try:
            rc = proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            rc = proc.wait()
        wall = time.perf_counter() - start
    return rc, wall, log_path.read_text(errors="replace")


def _score(folder: Path) -> float | None:
    results = json.loads((folder / "results.json").read_text())
    return results["policies"][results["algo"]].get("score")


def measure_seeds(
    pairs: Sequence[tuple[str, str]],
    root: Path,
    *,
    seeds: int = 5,
    repeats: int = 1,
    overrides: Sequence[str] = (),
    timeout: float = 1800.0,
    apart: bool = False,
) -> list[dict[str, Any]]:
    """One row per pair: the commands' median wall times, their ratio, the scores (``apart``:
    also the seeds one after another, ``stack_seeds=false``, to show what training them
    together saves)."""
    rows = []
    for env, algo in pairs:
        row: dict[str, Any] = {"env": env, "algo": algo, "seeds": seeds}
        walls: dict[str, list[float]] = {"one": [], "many": [], "apart": []}
        kinds = [("one", None), ("many", seeds)] + ([("apart", seeds)] if apart else [])
        print(f"seeds: {env} {algo}, 1 seed vs {seeds} seeds ...", flush=True)
        for repeat in range(repeats):
            for kind, count in kinds:
                folder = root / f"{env}_{algo}_{kind}_{repeat}"
                cmd = _command(env, algo, folder, count, overrides, apart=kind == "apart")
                rc, wall, text = _timed(cmd, folder, timeout)
                if rc != 0:
                    tail = " | ".join(text.strip().splitlines()[-3:])
                    rows.append({**row, "status": "failed", "error": tail or f"exit {rc}"})
                    break
                walls[kind].append(wall)
                if kind == "one":
                    row["one_seed_score"] = _score(folder)
                elif kind == "many":
                    scores = [_score(folder / f"seed{s}") for s in range(seeds)]
                    row["seed_scores"] = scores
                    row["together"] = "trained together" in text
            else:
                continue
            break
        else:
            one, many = statistics.median(walls["one"]), statistics.median(walls["many"])
            row.update(
                status="ok",
                one_seed_s=one,
                seeds_s=many,
                ratio=many / one,
                apart_s=statistics.median(walls["apart"]) if walls["apart"] else None,
                repeats=repeats,
                result="PASS" if many / one <= SEEDS_TARGET else "FAIL",
            )
            scores = [s for s in row["seed_scores"] if s is not None]
            row["mean_score"] = statistics.fmean(scores) if scores else None
            print(
                f"  1 seed {one:.1f} s, {seeds} seeds {many:.1f} s: x{many / one:.2f} "
                f"({'together' if row['together'] else 'one after another'}) {row['result']}",
                flush=True,
            )
            rows.append(row)
    return rows


def format_rows(rows: Sequence[dict[str, Any]]) -> list[str]:
    """The markdown table of :func:`measure_seeds`' rows."""
    if not rows:
        return []
    n = rows[0]["seeds"]
    lines = [
        f"## {n} seeds in one process: `seeds=[0..{n - 1}]` against one seed's whole command",
        "",
        f"Both whole commands on this machine, interleaved; target: at most {SEEDS_TARGET:g}x. "
        "Together: the seeds' networks stacked, one update for all; else one after another in "
        "the process (imports, baselines and optimum paid once).",
        "",
        f"| pair | 1 seed (s) | {n} seeds (s) | ratio | seeds trained | one after another (s) | "
        f"score, 1 seed | score, mean of {n} | result |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        pair = f"{row['env']} {row['algo']}"
        if row.get("status") != "ok":
            lines.append(f"| {pair} | failed: {row.get('error')} |")
            continue

        def fmt(x):
            return "–" if x is None else f"{x:.3f}"

        lines.append(
            f"| {pair} | {row['one_seed_s']:.1f} | {row['seeds_s']:.1f} | {row['ratio']:.2f}x | "
            f"{'together' if row['together'] else 'one after another'} | "
            f"{'–' if row.get('apart_s') is None else format(row['apart_s'], '.1f')} | "
            f"{fmt(row['one_seed_score'])} | {fmt(row['mean_score'])} | **{row['result']}** |"
        )
    lines.append("")
    return lines
