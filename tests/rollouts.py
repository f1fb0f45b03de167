"""Test helpers shared by the env test modules (imported as ``rollouts``: pytest puts tests/ on
``sys.path``)."""

from __future__ import annotations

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
