"""The one-step model every planner of :mod:`rl4eng.control` reads.

A :class:`StepModel` is a plant's control step written as a batched torch function of the state,
the action and the step index, with the boxes of the state and the action and the episode length.
The finite-horizon dynamic programme (:mod:`rl4eng.control.dp`), the receding-horizon MPC
(:mod:`rl4eng.control.mpc`) and the tuner's simulations read nothing else of the plant, so any plant
that can write this function gets them. The plant's parameters (and a fixed setpoint) are closed
over by ``step``; a time-varying setpoint or cost enters through ``t``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import torch

__all__ = ["StepFn", "StepModel"]

#: ``step(state (N, n_state), action (N, n_action), t (N,) int64) -> (next_state, reward (N,))``.
StepFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]


@dataclasses.dataclass(frozen=True)
class StepModel:
    """One control step of a plant, batched, as the planners (DP optimum, MPC, tuner) read it.

    Attributes:
        state_names: the state entries in order, e.g. ``("temperature",)`` or
            ``("level_1", "level_2")``; a policy built from the model reads these tensordict keys.
        state_low: ``(n_state,)`` lower bounds of the state (the DP grid's box, the clipping).
        state_high: ``(n_state,)`` upper bounds of the state.
        action_low: ``(n_action,)`` lower bounds of the continuous actuator.
        action_high: ``(n_action,)`` upper bounds of the continuous actuator.
        horizon: control steps per episode (the finite-horizon problem's length).
        step: ``step(state (N, n_state), action (N, n_action), t (N,) int64 step index) ->
            (next_state (N, n_state) clipped to [state_low, state_high], reward (N,))``, in the
            physical units of the plant (actions are physical values, not indices).
        action_values: ``(K, n_action)`` physical values of a discrete action set (the env's
            action ``i`` is ``action_values[i]``); ``None``: continuous in the bounds.
        time_invariant: ``step`` does not read ``t`` (fixed setpoint and costs): the planners
            then compute the grid's transitions once instead of at every step. Leave it ``False``
            when in doubt; it only saves time.
    """

    state_names: tuple[str, ...]
    state_low: torch.Tensor
    state_high: torch.Tensor
    action_low: torch.Tensor
    action_high: torch.Tensor
    horizon: int
    step: StepFn
    action_values: torch.Tensor | None = None
    time_invariant: bool = False

    def __post_init__(self) -> None:
        names = tuple(self.state_names)
        object.__setattr__(self, "state_names", names)
        for field in ("state_low", "state_high", "action_low", "action_high"):
            value = torch.as_tensor(getattr(self, field)).reshape(-1)
            object.__setattr__(self, field, value)
        if not names:
            raise ValueError("StepModel.state_names is empty: name at least one state")
        if self.state_low.numel() != len(names) or self.state_high.numel() != len(names):
            raise ValueError(
                f"StepModel: state_low/state_high must have one bound per state ({len(names)}: "
                f"{names}), got {self.state_low.numel()} and {self.state_high.numel()}"
            )
        if not bool((self.state_low < self.state_high).all()):
            raise ValueError("StepModel: every state_low must be below its state_high")
        if self.action_low.numel() != self.action_high.numel() or self.action_low.numel() == 0:
            raise ValueError("StepModel: action_low and action_high need one bound per action")
        if not bool((self.action_low <= self.action_high).all()):
            raise ValueError("StepModel: every action_low must be at most its action_high")
        if int(self.horizon) < 1:
            raise ValueError(f"StepModel.horizon={self.horizon!r} is invalid: it must be >= 1")
        object.__setattr__(self, "horizon", int(self.horizon))
        if self.action_values is not None:
            values = torch.as_tensor(self.action_values)
            if values.ndim == 1:
                values = values.unsqueeze(-1)
            if values.ndim != 2 or values.shape[-1] != self.n_action or values.shape[0] == 0:
                raise ValueError(
                    f"StepModel.action_values must be (K, {self.n_action}), got "
                    f"{tuple(values.shape)}"
                )
            object.__setattr__(self, "action_values", values)

    @property
    def n_state(self) -> int:
        """Number of state entries."""
        return len(self.state_names)

    @property
    def n_action(self) -> int:
        """Number of actuator entries."""
        return self.action_low.numel()

    @property
    def discrete(self) -> bool:
        """Whether the actions are a discrete set (:attr:`action_values`)."""
        return self.action_values is not None

    def discrete_for(self, env) -> bool:
        """Whether the actions are discrete, checked against ``env``'s action spec.

        Raises:
            ValueError: the model's and the env's actions are not of the same kind.
        """
        discrete = self.discrete
        spec_discrete = not env.action_spec.dtype.is_floating_point
        if spec_discrete != discrete:
            raise ValueError(
                f"the model's actions are {'discrete' if discrete else 'continuous'} but the "
                f"env's action spec is {'discrete' if spec_discrete else 'continuous'}: build the "
                "StepModel from this env"
            )
        return discrete
