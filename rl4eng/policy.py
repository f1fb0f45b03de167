"""What a policy is in rl4eng: a TensorDict module that reads keys and writes ``"action"``.

Trained agents (TorchRL actors), the classical baselines and the exact optimum all have this
interface, so the evaluation harness runs every one of them through the same loop and never
special-cases a controller.

A policy may keep per-plant memory (the PID's integral) *in the tensordict*, under its own root
keys: TorchRL's ``step_mdp(..., keep_other=True)`` (used by ``EnvBase.rollout`` and by our
harness) carries root keys that are not env outputs from one step to the next. At an episode
start (``step_count == 0``) the policy clears that memory, so partial resets need no extra care.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["FixedPolicy"]


class FixedPolicy(TensorDictModuleBase):
    """Base of the policies with nothing to learn (baselines and optima).

    Subclasses set ``in_keys`` and implement :meth:`act`, which maps the tensordict to the action
    tensor in the env's action format (continuous: float ``(*batch, 1)``; discrete: int64
    ``(*batch,)``).
    """

    out_keys: Sequence = ["action"]

    def __init__(self, in_keys: Sequence) -> None:
        super().__init__()
        self.in_keys = list(in_keys)
        self.out_keys = ["action"]

    def act(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Return the action for every plant of ``tensordict``."""
        raise NotImplementedError

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set("action", self.act(tensordict))
        return tensordict
