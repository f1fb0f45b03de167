"""The networks the algorithms learn with, chosen by name: the model registry.

A *model* is the network an algorithm is given, apart from the algorithm itself (as BenchMARL's
``ModelConfig.get_model``): the algorithm's config names it (``algo.model``, default ``mlp``) and
holds the model's own settings (``algo.model_kwargs``), and the agent asks the model to build its
network for the env it learns on. A model is a dataclass whose fields are its settings, registered
for one *kind* of network:

``q_network`` (:class:`QNetworkModel`, DQN's)
    the observation to one value per discrete action.
``actor_critic`` (:class:`ActorCriticModel`, PPO's)
    the actor's distribution parameters (discrete actions: logits; continuous: ``loc, scale``
    before the squash) and the critic's state value, from the observation.

The generic models are here (:mod:`rl4eng.models.mlp`: ``mlp`` for both kinds, ``dueling`` for
DQN); a plant's own networks live in the plant's folder and register there with
:func:`register_model` (``afterstate`` and ``afterstate_plan`` in
:mod:`rl4eng.plants.battery_market.models`, ``feedforward`` in
:mod:`rl4eng.plants.tank_varying.models`); its per-plant config (``conf/env_algo/*.yaml``) picks
it. Adding a model: a dataclass subclassing the kind's base with a ``name`` and a ``build``
method, decorated with ``@register_model``.
"""

from __future__ import annotations

from rl4eng.models.base import (
    MODELS,
    ActorCriticModel,
    AuxiliaryLoss,
    Model,
    QNetworkModel,
    get_model,
    register_model,
)

# The generic models register themselves when imported.
from rl4eng.models.mlp import DuelingQNetwork, MLPActorCritic, MLPQNetwork

__all__ = [
    "MODELS",
    "ActorCriticModel",
    "AuxiliaryLoss",
    "DuelingQNetwork",
    "MLPActorCritic",
    "MLPQNetwork",
    "Model",
    "QNetworkModel",
    "get_model",
    "register_model",
]
