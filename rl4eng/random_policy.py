"""The uniform random policy, with its own seeded generator for paired comparisons.

It is the grid world's reference policy and a sanity floor for the other envs. The random
numbers come from the policy's own :class:`torch.Generator`, seeded at construction and by
:meth:`RandomPolicy.reset_seed`, never from torch's global generator: two evaluations that start
from the same seed (a fresh policy, or ``reset_seed()`` in between) at the same batch size draw
identical actions, whatever else ran in between.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from rl4eng.plants.env import EngineeringEnv
from rl4eng.policy import FixedPolicy

__all__ = ["RandomPolicy"]


class RandomPolicy(FixedPolicy):
    """Uniform random actions in the env's action spec.

    Continuous actions are uniform in ``[low, high]`` of the spec (the tank: ``[0, max_inflow]``
    m^3/s), float ``(*batch, *action_shape)``; discrete actions are uniform indices, int64
    ``(*batch,)``.

    Args:
        env: the env whose action spec is sampled (any batch size: the policy follows the batch
            size of the tensordict it is given).
        seed: seed of the policy's own generator.

    Attributes:
        seed: the seed that :meth:`reset_seed` restores by default.
        generator: the policy's :class:`torch.Generator`.
    """

    def __init__(self, env: EngineeringEnv, *, seed: int = 0) -> None:
        super().__init__(["step_count"])
        spec = env.action_spec
        self.discrete = env.discrete_actions
        # The spec has the env's batch shape in front; keep only the per-plant action shape.
        self.action_shape = spec.shape[len(env.batch_size) :]
        if self.discrete:
            self.n = env.n_actions
        else:
            flat = (-1, *self.action_shape)
            self.low = spec.space.low.reshape(flat)[0].clone()
            self.high = spec.space.high.reshape(flat)[0].clone()
        self.device = env.device
        self.generator = torch.Generator(device=env.device)
        self.seed = int(seed)
        self.reset_seed()

    def reset_seed(self, seed: int | None = None) -> None:
        """Restart the random stream from ``seed`` (default: the construction seed)."""
        if seed is not None:
            self.seed = int(seed)
        self.generator.manual_seed(self.seed)

    def act(self, tensordict: TensorDictBase) -> torch.Tensor:
        """A uniform random action for every plant of ``tensordict``."""
        shape = (*tensordict.batch_size, *self.action_shape)
        if self.discrete:
            return torch.randint(
                self.n, shape, generator=self.generator, device=self.device, dtype=torch.int64
            )
        u = torch.rand(shape, generator=self.generator, device=self.device)
        return self.low + (self.high - self.low) * u

    def extra_repr(self) -> str:
        kind = (
            f"n={self.n}"
            if self.discrete
            else f"low={self.low.tolist()}, high={self.high.tolist()}"
        )
        return f"{kind}, seed={self.seed}"
