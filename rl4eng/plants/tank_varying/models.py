"""The varying tank's own actor for PPO: a feedforward plus a learnt feedback (``algo.model=feedforward``).

The observer (``env.observer=true``) estimates the steady-state inflow that holds the level at the
setpoint; a control engineer would feed that forward and let a feedback correct what is left.
:class:`FeedforwardActorCritic` builds that actor: the Gaussian's location is the observed
steady-state inflow plus the network's output (:class:`FeedforwardLocation`), and with
``feedback=error_gain`` that output is the filtered tracking error times a learnt, state-dependent
gain (zero at the setpoint whatever the weights: offset-free where the estimate is), with
``feedback=corrective_gain`` (the shipped setting) a gain constrained to act against the error.
The critic is the generic MLP's.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any, ClassVar

import torch
from torch import nn

from rl4eng.errors import ConfigError
from rl4eng.models import register_model
from rl4eng.models.mlp import MLPActorCritic

if TYPE_CHECKING:
    from rl4eng.plants.env import EngineeringEnv

__all__ = ["FEEDBACKS", "FeedforwardActorCritic", "FeedforwardLocation"]

#: the feedbacks the feedforward actor adds (``algo.model_kwargs.feedback``).
FEEDBACKS = ("free", "error_gain", "corrective_gain")


class FeedforwardLocation(nn.Module):
    """The Gaussian's location as a feedforward plus a learnt feedback, before the squash.

    ``TanhNormal`` (``tanh_loc=False``, TorchRL's default) acts deterministically with
    ``low + (high - low) (tanh(loc) + 1) / 2``. This module adds to the network's ``loc`` the
    pre-squash image of the observed feedforward action ``u_ff``,
    ``atanh(2 (u_ff - low) / (high - low) - 1)``, clamped away from the bounds, so that a zero
    feedback acts ``u_ff`` (clipped to ``[low, high]``) and the network learns only the
    correction: a control engineer's feedforward + feedback. With ``error_index`` the feedback is
    ``error * gain(observation)``, the network's output a state-dependent gain on the observed
    tracking error: zero at the setpoint whatever the weights.

    Args:
        params: maps the observation to ``(loc, scale)`` (the network and its
            ``NormalParamExtractor``).
        index: where the feedforward action is in the observation (unscaled, action units).
        low: the action's lower bound.
        high: the action's upper bound.
        error_index: where the tracking error is in the observation (unscaled); ``None``: the
            network's output is the feedback itself.
        corrective: with ``error_index``, the feedback is ``-softplus(output) * error``: a
            non-negative gain on the error (measured - setpoint), always corrective.
    """

    #: how close to +-1 the feedforward's squashed image may get (atanh(1 - 1e-4) = 4.95).
    margin = 1e-4

    def __init__(
        self,
        params: nn.Module,
        index: int,
        low: torch.Tensor,
        high: torch.Tensor,
        error_index: int | None = None,
        corrective: bool = False,
    ):
        super().__init__()
        self.corrective = bool(corrective)
        self.params = params
        self.index = int(index)
        self.error_index = error_index
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32).clone())
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32).clone())

    def forward(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc, scale = self.params(observation)
        if self.error_index is not None:
            if self.corrective:
                loc = -nn.functional.softplus(loc)
            loc = loc * observation[..., self.error_index : self.error_index + 1]
        feedforward = observation[..., self.index : self.index + 1]
        squashed = 2.0 * (feedforward - self.low) / (self.high - self.low) - 1.0
        squashed = squashed.clamp(-1.0 + self.margin, 1.0 - self.margin)
        return loc + torch.atanh(squashed), scale


@register_model
@dataclasses.dataclass
class FeedforwardActorCritic(MLPActorCritic):
    """PPO's actor as the observed steady-state action plus a learnt feedback (continuous actions).

    Needs an env that observes its steady-state action (``env.steady_state_action_index``: the
    varying tank with ``env.observer=true``), and for a gain feedback its tracking error
    (``env.tracking_error_index``).
    """

    name: ClassVar[str] = "feedforward"
    #: its seeds train as one stack (plain tensor operations: vmap batches them; three seeds of
    #: 102,400 frames took 35.8 s together against 38.3 s one after another, one thread).
    stacks: ClassVar[bool] = True
    scaled_observation: ClassVar[bool] = False  # reads the observation in its units
    action_distributions: ClassVar[tuple[str, ...]] = ("tanh_normal",)  # adds before the squash
    #: the feedback added to the feedforward: ``free`` (the network's output), ``error_gain``
    #: (the filtered tracking error times the network's output, a learnt gain) or
    #: ``corrective_gain`` (that gain through ``softplus``: it always acts against the error, the
    #: env's error being measured - setpoint, and no weights turn it into a positive feedback).
    feedback: str = "corrective_gain"

    def __post_init__(self) -> None:
        if self.feedback not in FEEDBACKS:
            raise ConfigError(
                f"algo.model_kwargs.feedback={self.feedback!r} is invalid: it must be one of "
                f"{', '.join(FEEDBACKS)}"
            )

    def actor(self, env: EngineeringEnv, algo: Any, *, device) -> nn.Module:
        index = env.steady_state_action_index
        if env.discrete_actions or index is None:
            raise ConfigError(
                "algo.model=feedforward needs an env that observes its steady-state action, "
                f"which env={env.name} here does not: use env.observer=true (continuous actions) "
                "or algo.model=mlp"
            )
        error_index = None
        if self.feedback != "free":
            error_index = env.tracking_error_index
            if error_index is None:
                raise ConfigError(
                    f"algo.model_kwargs.feedback={self.feedback} needs an env that observes its "
                    f"tracking error, which env={env.name} here does not: use env.observer=true, "
                    "or algo.model_kwargs.feedback=free"
                )
        spec = env.action_spec_unbatched.to(device)
        return FeedforwardLocation(
            super().actor(env, algo, device=device),
            index,
            spec.space.low,
            spec.space.high,
            error_index,
            corrective=self.feedback == "corrective_gain",
        )
