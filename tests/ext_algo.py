"""An algorithm defined outside the package, as a user would write one: a linear-Gaussian policy.

The action is ``clip(W obs + b + std * noise)`` within the action bounds; each batch takes one
REINFORCE step (the log-likelihood of the sampled actions weighted by the reward's deviation from
the batch mean, a one-step credit that is crude but honest). It learns continuous actions only
(``supports_discrete_actions = False``), so the pairing code trains it on the continuous plants
and refuses it on the others. ``register_agent`` below is the one call that makes ``algo=linear_
gaussian`` known to every command; ``tests/test_extending.py`` imports this module.
"""

from __future__ import annotations

import dataclasses

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn

from rl4eng.agents import Agent, AlgoConfig, register_agent
from rl4eng.agents.base import make_adam, setting


@dataclasses.dataclass
class LinearGaussianConfig(AlgoConfig):
    """A linear-Gaussian policy learnt by one REINFORCE step per batch."""

    #: registry name of the algorithm.
    name: str = "linear_gaussian"
    #: frames (plant-steps) to collect in total.
    total_frames: int = 4_096
    #: steps per plant in each collected batch.
    steps_per_batch: int = 8
    #: Adam's learning rate.
    lr: float = setting(1e-2, range="> 0")
    #: the exploration noise, as a fraction of the action range.
    std: float = setting(0.2, range="> 0")


class _Mean(nn.Module):
    """``obs -> clip(W obs + b)``: starts at the middle of the action range."""

    def __init__(self, n_obs: int, low: torch.Tensor, high: torch.Tensor) -> None:
        super().__init__()
        self.linear = nn.Linear(n_obs, low.numel())
        nn.init.zeros_(self.linear.weight)
        with torch.no_grad():
            self.linear.bias.copy_((low + high).reshape(-1) / 2)
        self.register_buffer("low", low.reshape(-1).clone())
        self.register_buffer("high", high.reshape(-1).clone())

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.linear(observation)


class LinearGaussianAgent(Agent):
    """A linear policy with Gaussian exploration, for continuous actions only."""

    name = "linear_gaussian"
    on_policy = True
    supports_discrete_actions = False

    def __init__(self, env, cfg: LinearGaussianConfig, *, device) -> None:
        super().__init__(env, cfg, device=device)
        spec = env.action_spec_unbatched
        low, high = spec.space.low.to(self.device), spec.space.high.to(self.device)
        n_obs = env.observation_spec["observation"].shape[-1]
        self.mean = _Mean(n_obs, low, high).to(self.device)
        self.std = float(cfg.std) * (high - low).reshape(-1)
        self.optimizer = make_adam(self.mean.parameters(), cfg.lr)
        self.eval_policy = TensorDictModule(
            lambda obs: torch.minimum(torch.maximum(self.mean(obs), self.mean.low), self.mean.high),
            in_keys=["observation"],
            out_keys=["action"],
        )
        self.collection_policy = TensorDictModule(
            self._explore, in_keys=["observation"], out_keys=["action", "raw_action"]
        )

    def _explore(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            raw = self.mean(observation) + self.std * torch.randn_like(self.mean(observation))
        return torch.minimum(torch.maximum(raw, self.mean.low), self.mean.high), raw

    def update(self, batch: TensorDictBase, frames: int) -> dict[str, float]:
        reward = batch["next", "reward"].reshape(-1)
        advantage = (reward - reward.mean()) / (reward.std() + 1e-8)
        mean = self.mean(batch["observation"].reshape(reward.numel(), -1))
        raw = batch["raw_action"].reshape(mean.shape)
        log_prob = -(((raw - mean) / self.std) ** 2).sum(-1) / 2
        loss = -(log_prob * advantage).mean()
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()
        return {"loss": float(loss.detach()), "std": float(self.std.mean())}


register_agent(LinearGaussianAgent, LinearGaussianConfig)  # the one call
