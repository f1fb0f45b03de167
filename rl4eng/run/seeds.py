"""``seeds=[0,1,2,3,4]``: several seeds in one process, each a run of its own.

Each seed is a whole run of its own, in ``RUN/seed<s>/`` (the run folder, ``results.json``,
``checkpoint.pt``, logs and figures in today's format, so ``report``, ``bench`` and ``evaluate
checkpoint=RUN/seed<s>`` read it as any run). The process pays its imports once, and the plant's
baselines, optimum and their evaluations once (:mod:`rl4eng.run.shared`). The seeds train

* together, as one stack (:mod:`rl4eng.run.stacked`), where the agent stacks
  (:meth:`rl4eng.agents.Agent.stacks`: PPO, DQN, tabular Q-learning) and ``stack_seeds`` is on;
* else one after another, each to the results it would have in a process of its own.

``RUN/seeds.json`` names the seeds and the command's overrides: ``python -m rl4eng.train
resume=RUN`` continues an interrupted one (finished seeds are kept; the others resume from their
checkpoints, together when they stopped at one frame, or start).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from rl4eng.cli import run_dir
from rl4eng.io import atomic_write
from rl4eng.overrides import task_overrides
from rl4eng.run.checkpoint import SEEDS_FILE, is_seeds_folder, load_checkpoint
from rl4eng.run.loop import TrainingInterrupted
from rl4eng.run.resume import continuation, kept_override

__all__ = ["run_seeds", "seed_folder"]


def train_stacked(pending):
    """:func:`rl4eng.run.stacked.train_stacked` (imported when a stack trains)."""
    from rl4eng.run.stacked import train_stacked as train

    return train(pending)


def seed_folder(folder: str | Path, seed: int) -> Path:
    """The run folder of ``seed`` inside a seeds run's folder."""
    return Path(folder) / f"seed{int(seed)}"


def run_seeds(
    run: Callable[[DictConfig, Path], dict[str, Any]], cfg: DictConfig, out_dir=None
) -> dict[str, Any]:
    """``run(cfg_of_seed, folder)`` for each seed of ``cfg.seeds``; their results by seed.

    A seed whose folder holds a finished run is not run again; one with a checkpoint resumes
    from it (a seeds run continued with ``resume=RUN``). An interruption says to resume the
    whole seeds run (``TrainingInterrupted.resume``).
    """
    folder = Path(out_dir) if out_dir is not None else run_dir()
    seeds = [int(s) for s in cfg.seeds]
    record = {"seeds": seeds, "overrides": [o for o in task_overrides() if kept_override(o)]}
    folder.mkdir(parents=True, exist_ok=True)
    if not is_seeds_folder(folder):
        atomic_write(folder / SEEDS_FILE, json.dumps(record, indent=2) + "\n")
    results: dict[int, dict[str, Any]] = {}
    pending: list[tuple[int, Path, DictConfig]] = []
    for seed in seeds:
        target = seed_folder(folder, seed)
        one = cfg.copy()
        one.seed, one.seeds = seed, None
        one.resume, finished = continuation(target)
        if finished is not None:
            print(f"seeds: seed {seed} finished before ({target}): kept")
            results[seed] = finished
        else:
            pending.append((seed, target, one))
    stacked = _stacked(cfg, pending)
    try:
        if stacked:
            listed = ", ".join(str(seed) for seed, _, _ in pending)
            print(f"seeds: {listed} trained together (one stack) in {folder}")
            results |= train_stacked(pending)
        for seed, target, one in [] if stacked else pending:
            print(f"seeds: seed {seed} ({seeds.index(seed) + 1} of {len(seeds)}) in {target}")
            results[seed] = run(one, target)
    except TrainingInterrupted as exc:
        exc.resume = folder
        raise
    results = {seed: results[seed] for seed in seeds}
    _print_summary(results)
    return {"seeds": results}


def _stacked(cfg: DictConfig, pending: list[tuple[int, Path, DictConfig]]) -> bool:
    """Whether the seeds left to train go as one stack: ``stack_seeds`` on, an agent that
    stacks, more than one seed, and all of them fresh or stopped at one checkpoint frame."""
    from rl4eng.agents import AGENTS, algo_config

    if not cfg.get("stack_seeds", True) or len(pending) < 2:
        return False
    if not AGENTS[cfg.algo.name][0].stacks(algo_config(cfg)):
        return False
    frames = {
        None if one.resume is None else int(load_checkpoint(one.resume)["train"]["frames"])
        for _, _, one in pending
    }
    return len(frames) == 1


def _print_summary(results: dict[int, dict[str, Any]]) -> None:
    for seed, result in results.items():
        agent = result.get("algo")
        entry = result.get("policies", {}).get(agent, {})
        score = entry.get("score")
        shown = "no score" if score is None else f"score {score:.3f}"
        print(f"seeds: seed {seed}: {agent} {shown}")
