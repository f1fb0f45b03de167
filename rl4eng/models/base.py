"""A model: the dataclass of a network's settings that builds it; the registry of models."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, ClassVar

from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from rl4eng.errors import ConfigError

if TYPE_CHECKING:
    import torch
    from tensordict import TensorDictBase
    from torch import nn

    from rl4eng.plants.env import EngineeringEnv

__all__ = [
    "MODELS",
    "ActorCriticModel",
    "AuxiliaryLoss",
    "Model",
    "QNetworkModel",
    "get_model",
    "register_model",
]


@dataclasses.dataclass
class Model:
    """Base of every model: its dataclass fields are its settings (``algo.model_kwargs``)."""

    #: registry name (the value of ``algo.model``).
    name: ClassVar[str] = ""
    #: the kind of network it builds (which algorithms can use it).
    kind: ClassVar[str] = ""
    #: the model may be given the observation standardised (``algo.obs_norm``); False for a
    #: model that reads it in its physical units (a plant's own, e.g. the afterstate network).
    scaled_observation: ClassVar[bool] = True
    #: several seeds' networks of this model train as one stack (``seeds=[...]``: its network
    #: called through ``torch.vmap``, :mod:`rl4eng.agents.stack`). Off unless the model's ops
    #: batch well under ``vmap``: measured, the market battery's afterstate network (in-place
    #: indexing, its dynamics) trained 8x slower stacked than its seeds one after another.
    stacks: ClassVar[bool] = False


@dataclasses.dataclass
class QNetworkModel(Model):
    """A value network for DQN: ``observation (..., n_obs)`` to action values ``(..., n_actions)``."""

    kind: ClassVar[str] = "q_network"

    def build(self, env: EngineeringEnv, algo: Any, *, device: torch.device) -> nn.Module:
        """The network for ``env``, sized by the algorithm's config ``algo`` (``hidden`` ...).

        Raises:
            IncompatibleEnv: the model cannot serve this env.
        """
        raise NotImplementedError

    def auxiliary_loss(
        self, network: nn.Module, algo: Any, *, device: torch.device
    ) -> AuxiliaryLoss | None:
        """A loss of the model's own that DQN adds to each gradient step's (``None``: none)."""
        return None


@dataclasses.dataclass
class ActorCriticModel(Model):
    """PPO's actor network and critic, both from the observation."""

    kind: ClassVar[str] = "actor_critic"
    #: the continuous-action distributions its actor's ``(loc, scale)`` suit
    #: (``algo.action_distribution``).
    action_distributions: ClassVar[tuple[str, ...]] = ("normal", "tanh_normal")

    def actor(self, env: EngineeringEnv, algo: Any, *, device: torch.device) -> nn.Module:
        """The actor's network: logits ``(..., n_actions)`` for discrete actions, else the
        Gaussian's ``(loc, scale)``, each ``(..., action dims)``: in half-ranges of the action
        around its centre (``normal``) or before ``TanhNormal``'s squash (``tanh_normal``).

        Raises:
            ConfigError: the model cannot serve this env.
        """
        raise NotImplementedError

    def critic(self, env: EngineeringEnv, algo: Any, *, device: torch.device) -> nn.Module:
        """The critic's network: the state value ``(..., 1)``."""
        raise NotImplementedError


class AuxiliaryLoss:
    """A second loss a model trains its network by, beside the algorithm's (DQN's TD loss).

    It keeps what it learns from (:meth:`remember`, from every collected batch), draws its
    samples once per update (:meth:`sample`) and gives the loss of one gradient step's slice of
    them (:meth:`loss`); :meth:`state_dict` goes into the agent's checkpoint.
    """

    #: the key of its mean value in the update's metrics.
    metric: str = "loss_auxiliary"

    def remember(self, batch: TensorDictBase) -> None:
        """Keep what it needs of a collected ``(envs, steps)`` batch."""

    def sample(self) -> TensorDictBase | None:
        """One draw for all the gradient steps of an update (``None``: nothing to learn yet)."""
        return None

    def loss(self, samples: TensorDictBase, value_loss: Any) -> torch.Tensor:
        """The loss on one gradient step's ``samples``; ``value_loss`` is DQN's ``DQNLoss``."""
        raise NotImplementedError

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint keeps of it (plain data and tensors)."""
        return {}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned (as part of the agent's extra state)."""


#: registry: kind -> model name -> its dataclass.
MODELS: dict[str, dict[str, type[Model]]] = {
    QNetworkModel.kind: {},
    ActorCriticModel.kind: {},
}


def register_model(cls: type[Model]) -> type[Model]:
    """Class decorator: register the model dataclass ``cls`` under its ``kind`` and ``name``."""
    if not cls.name or cls.kind not in MODELS:
        raise ValueError(
            f"{cls.__name__} needs a name and a kind among {sorted(MODELS)} to be registered"
        )
    MODELS[cls.kind][cls.name] = cls
    return cls


def get_model(kind: str, name: str, settings: Mapping[str, Any] | None = None) -> Model:
    """The model registered as ``name`` for ``kind``, with its ``settings`` (type-checked).

    Raises:
        ConfigError: no such model, a setting it does not have, or a value of the wrong type or
            out of its range (one line naming ``algo.model`` or ``algo.model_kwargs.<key>``).
    """
    models = MODELS[kind]
    if name not in models:
        raise ConfigError(
            f"algo.model={name} is not one of the {kind} models: choose one of "
            f"{', '.join(sorted(models))}"
        )
    cls = models[name]
    settings = dict(settings or {})
    known = [field.name for field in dataclasses.fields(cls)]
    unknown = [key for key in settings if key not in known]
    if unknown:
        has = f"its settings are {', '.join(known)}" if known else "it has no settings"
        raise ConfigError(
            f"algo.model_kwargs.{unknown[0]} is not a setting of algo.model={name} ({has})"
        )
    try:  # OmegaConf converts and checks the types, as for every other config value
        return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(cls), settings))
    except OmegaConfBaseException as exc:
        key = getattr(exc, "full_key", None) or "?"
        raise ConfigError(
            f"algo.model_kwargs.{key} of algo.model={name} is invalid: {str(exc).splitlines()[0]}"
        ) from None
