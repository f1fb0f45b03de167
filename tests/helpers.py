"""Helpers shared by the test modules (imported as ``helpers``: pytest puts tests/ on ``sys.path``).

Fixtures live in ``conftest.py``; plain functions here.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp


def drive(env, actions, td=None) -> TensorDict:
    """Step ``env`` through ``actions`` (no auto-reset) from ``td`` (a fresh reset if ``None``).

    Returns the stacked transitions, batch shape ``(steps, *env.batch_size)``.
    """
    td = env.reset() if td is None else td
    steps = []
    for action in actions:
        td["action"] = action
        td = env.step(td)
        steps.append(td.clone())
        td = step_mdp(td)
    return torch.stack(steps, dim=0)


def subprocess_env() -> dict[str, str]:
    """The environment of a command a test runs: TorchRL's warnings off, Hydra's short errors."""
    return dict(os.environ, RL_WARNINGS="False", HYDRA_FULL_ERROR="0", PYTHONUNBUFFERED="1")


def run_cli(args: list[str], cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    """``python *args`` in ``cwd`` (e.g. ``["-m", "rl4eng.train", "env=tank"]``), output captured."""
    return subprocess.run(
        [sys.executable, *args],
        cwd=cwd,
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def run_results(folder: Path) -> dict:
    """A run's results.json without what differs between two runs of it (timings, provenance)."""
    data = json.loads((folder / "results.json").read_text())
    for key in ("train", "provenance"):
        data.pop(key, None)
    return data
