"""The generic models: TorchRL's MLP (DQN's Q-network, PPO's actor and critic), a dueling Q-net.

They read the observation as a plain vector, optionally multiplied by a fixed per-feature scale
first (``algo.obs_scale``, :class:`ObservationScale`), and know nothing of the plant.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any, ClassVar

import torch
from tensordict.nn import NormalParamExtractor
from torch import nn
from torchrl.modules import MLP
from torchrl.modules.models.models import DuelingMlpDQNet

from rl4eng.errors import ConfigError
from rl4eng.models.base import ActorCriticModel, QNetworkModel, register_model

if TYPE_CHECKING:
    from rl4eng.plants.env import EngineeringEnv

__all__ = ["DuelingQNetwork", "MLPActorCritic", "MLPQNetwork", "ObservationScale", "scaled_mlp"]


class ObservationScale(nn.Module):
    """Multiply the observation by a fixed per-feature scale (``algo.obs_scale``) before a network.

    Args:
        scale: one factor per observation feature (empty: 1, no scaling).
        env: the env observed; a scale of another length is a :class:`ConfigError`.
        device: where the scale lives.
    """

    def __init__(self, scale: list[float], env: EngineeringEnv, device) -> None:
        super().__init__()
        n_obs = env.observation_spec["observation"].shape[-1]
        if scale and len(scale) != n_obs:
            raise ConfigError(
                f"algo.obs_scale has {len(scale)} entries but env={env.name} observes {n_obs}: "
                f"give {n_obs} factors, one per observation feature, or algo.obs_scale=[] for none"
            )
        self.register_buffer("scale", torch.tensor(list(scale) or [1.0], device=device))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale


def n_observations(env: EngineeringEnv) -> int:
    """Length of the env's ``observation`` vector."""
    return env.observation_spec["observation"].shape[-1]


def scaled_mlp(
    env: EngineeringEnv, algo: Any, out_features: int, activation: type[nn.Module], device
) -> nn.Module:
    """``ObservationScale(algo.obs_scale)`` then an MLP of ``algo.hidden`` (PPO's networks)."""
    body = MLP(
        in_features=n_observations(env),
        out_features=out_features,
        num_cells=list(algo.hidden),
        activation_class=activation,
        device=device,
    )
    return nn.Sequential(ObservationScale(algo.obs_scale, env, device), body)


def _scaled_if_asked(network: nn.Module, env: EngineeringEnv, algo: Any, device) -> nn.Module:
    # No scaling layer without algo.obs_scale: the chapter plants' DQN (and its checkpoints).
    if not algo.obs_scale:
        return network
    return nn.Sequential(ObservationScale(algo.obs_scale, env, device), network)


@register_model
@dataclasses.dataclass
class MLPQNetwork(QNetworkModel):
    """DQN's default: an MLP (ReLU, ``algo.hidden``) from the observation to the action values."""

    stacks: ClassVar[bool] = True  # plain layers: vmap batches them
    name: ClassVar[str] = "mlp"

    def build(self, env: EngineeringEnv, algo: Any, *, device) -> nn.Module:
        network = MLP(
            in_features=n_observations(env),
            out_features=env.n_actions,
            num_cells=list(algo.hidden),
            activation_class=nn.ReLU,
            device=device,
        )
        return _scaled_if_asked(network, env, algo, device)


@register_model
@dataclasses.dataclass
class DuelingQNetwork(QNetworkModel):
    """TorchRL's ``DuelingMlpDQNet``: a shared trunk of ``algo.hidden``, then a state value and
    per-action advantages."""

    stacks: ClassVar[bool] = True  # plain layers: vmap batches them
    name: ClassVar[str] = "dueling"

    def build(self, env: EngineeringEnv, algo: Any, *, device) -> nn.Module:
        hidden = list(algo.hidden)
        network = DuelingMlpDQNet(
            env.n_actions,
            mlp_kwargs_feature={
                "in_features": n_observations(env),
                "num_cells": hidden[:-1],
                "out_features": hidden[-1],
                "activation_class": nn.ReLU,
            },
            mlp_kwargs_output={"in_features": hidden[-1], "depth": 0},
            device=device,
        )
        return _scaled_if_asked(network, env, algo, device)


@register_model
@dataclasses.dataclass
class MLPActorCritic(ActorCriticModel):
    """PPO's default: two MLPs (tanh, ``algo.hidden``) on the scaled observation.

    The actor gives the logits of discrete actions, or for continuous ones the Gaussian's
    location and a scale (``NormalParamExtractor``: a softplus that is 1 at a zero output).
    """

    stacks: ClassVar[bool] = True  # plain layers: vmap batches them
    name: ClassVar[str] = "mlp"

    def actor(self, env: EngineeringEnv, algo: Any, *, device) -> nn.Module:
        if env.discrete_actions:
            return scaled_mlp(env, algo, env.n_actions, nn.Tanh, device)
        n_act = env.action_spec_unbatched.shape[-1]
        head = NormalParamExtractor(scale_mapping="biased_softplus_1.0")
        return nn.Sequential(scaled_mlp(env, algo, 2 * n_act, nn.Tanh, device), head)

    def critic(self, env: EngineeringEnv, algo: Any, *, device) -> nn.Module:
        return scaled_mlp(env, algo, 1, nn.Tanh, device)
