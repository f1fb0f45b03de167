"""PID control of the tank level, as a batched TensorDict policy.

Two flavours share one control law (:func:`pid_output`):

* the **chapter's PID** (section "Comparison: RL vs PID Control"): ``Kp = 0.8, Ki = 0.1,
  Kd = 0.2``, the derivative taken on the error with ``prev_error = 0`` at the episode start (so
  the first step has the chapter's *derivative kick*), no anti-windup, output clipped to
  ``[0, max_inflow]``;
* the **tuned PID**: conditional-integration anti-windup and the derivative taken on the
  measurement (no kick at the start or at setpoint steps), with gains found by
  :func:`rl4eng.plants.tank.tuning.tune_pid`.

The per-plant memory (integral, previous error or previous measurement) lives in the tensordict
under root keys ``"<prefix>_integral"`` and ``"<prefix>_prev_error"`` /
``"<prefix>_prev_measurement"`` (shape ``(*batch, 1)``), which ``step_mdp(..., keep_other=True)``
carries to the next step. Where ``step_count == 0`` (episode start) or the key is absent, the
memory is cleared, so partial resets need no extra care.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from rl4eng.plants.tank.env import TankLevelEnv
from rl4eng.policy import FixedPolicy

__all__ = [
    "CHAPTER_GAINS",
    "PIDPolicy",
    "chapter_pid",
    "nearest_index",
    "pid_output",
]

#: the chapter's hand-tuned gains ``(Kp, Ki, Kd)``.
CHAPTER_GAINS = (0.8, 0.1, 0.2)

Gain = float | torch.Tensor


def nearest_index(value: torch.Tensor, levels: torch.Tensor) -> torch.Tensor:
    """Index of the entry of ``levels`` nearest to each ``value`` (ties go to the lower index).

    Args:
        value: any shape ``(...)``.
        levels: 1-D tensor of the admissible values (e.g. the tank's flow rates in m^3/s).

    Returns:
        int64 tensor of shape ``(...)``.
    """
    return (value.unsqueeze(-1) - levels).abs().argmin(dim=-1)


def pid_output(
    error: torch.Tensor,
    integral: torch.Tensor,
    derivative: torch.Tensor,
    *,
    kp: Gain,
    ki: Gain,
    kd: Gain,
    dt: float,
    low: float,
    high: float,
    anti_windup: bool,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One step of the PID law: ``u = clip(Kp e + Ki I + Kd d, low, high)`` with ``I += e dt``.

    This is the only copy of the control law: :class:`PIDPolicy` and the batched tuner call it.

    Args:
        error: setpoint minus measurement (m).
        integral: integral of the error up to the previous step (m s).
        derivative: the derivative term's signal (m/s): ``(e - e_prev) / dt`` for the chapter's
            PID, ``-(y - y_prev) / dt`` for the derivative on the measurement.
        kp: proportional gain (m^2/s per m), a float or a tensor broadcastable to ``error``.
        ki: integral gain (m^2/s per m s).
        kd: derivative gain (m^2/s per m/s).
        dt: control period (s).
        low: lower actuator limit (m^3/s).
        high: upper actuator limit (m^3/s).
        anti_windup: conditional integration: where the unclipped output saturates in the
            direction the integral would push it further (``u > high`` with ``Ki e > 0``, or
            ``u < low`` with ``Ki e < 0``), the integral is left unchanged.

    Returns:
        ``(output, integral)``: the clipped output (m^3/s) and the updated integral (m s).
    """
    proportional = kp * error
    damping = kd * derivative
    new_integral = integral + error * dt
    raw = proportional + ki * new_integral + damping
    if anti_windup:
        # Integrating while the actuator is pinned only stores error that must later be undone
        # by overshooting; freezing the integral there is the classic clamping scheme.
        push = ki * error
        winding = ((raw > high) & (push > 0)) | ((raw < low) & (push < 0))
        new_integral = torch.where(winding, integral, new_integral)
        raw = proportional + ki * new_integral + damping
    return raw.clamp(low, high), new_integral


def _as_gain(gain: Gain) -> Gain:
    # A per-plant gain tensor has the batch shape; the signals have shape (*batch, 1).
    if isinstance(gain, torch.Tensor):
        return gain.unsqueeze(-1) if gain.ndim > 0 else gain
    return float(gain)


class PIDPolicy(FixedPolicy):
    """A batched PID controller of :class:`~rl4eng.plants.tank.env.TankLevelEnv`.

    Reads the measured level ``observation[..., 0]`` (m), the ``"setpoint"`` (m) and
    ``"step_count"``; writes ``"action"`` (continuous: inflow in m^3/s, float ``(*batch, 1)``;
    discrete: the index of the flow rate nearest to the PID output, int64 ``(*batch,)``) and its
    memory keys.

    Args:
        env: the tank env whose action format, ``dt`` and actuator limits are used (any batch
            size: the policy works at every batch size).
        kp: proportional gain (m^2/s per m): a float, or a tensor of the batch shape (or
            broadcastable to it) for one gain per plant.
        ki: integral gain (m^2/s per m s), float or per-plant tensor.
        kd: derivative gain (m^2/s per m/s), float or per-plant tensor.
        anti_windup: freeze the integral while the output saturates in the error's direction.
        derivative_on_measurement: differentiate ``-measurement`` instead of the error (no kick
            at the start or at setpoint steps); at an episode start the derivative term is 0.
        dt: control period in s (default ``env.dt``).
        memory_prefix: prefix of the tensordict keys holding the memory.

    Attributes:
        kp, ki, kd: the gains as given.
        low, high: actuator limits in m^3/s: ``[0, max_inflow]`` for continuous actions, the
            smallest and largest flow rate for discrete ones.
        memory_keys: the root keys of the per-plant memory.
    """

    def __init__(
        self,
        env: TankLevelEnv,
        *,
        kp: Gain,
        ki: Gain,
        kd: Gain,
        anti_windup: bool = False,
        derivative_on_measurement: bool = False,
        dt: float | None = None,
        memory_prefix: str = "pid",
    ) -> None:
        super().__init__(["observation", "setpoint", "step_count"])
        self.kp, self.ki, self.kd = kp, ki, kd
        self.anti_windup = bool(anti_windup)
        self.derivative_on_measurement = bool(derivative_on_measurement)
        self.dt = float(env.dt if dt is None else dt)
        self.discrete = env.action_mode == "discrete"
        self.flow_rates = env.flow_rates.clone()
        if self.discrete:
            # Saturation (for the anti-windup) happens at the extreme rates; clipping to them
            # first leaves the nearest rate unchanged.
            self.low = float(self.flow_rates.min())
            self.high = float(self.flow_rates.max())
        else:
            self.low, self.high = 0.0, float(env.max_inflow)
        self.integral_key = f"{memory_prefix}_integral"
        second = "prev_measurement" if self.derivative_on_measurement else "prev_error"
        self.previous_key = f"{memory_prefix}_{second}"
        self.memory_keys = [self.integral_key, self.previous_key]
        self.out_keys = ["action", *self.memory_keys]

    def control(
        self,
        measurement: torch.Tensor,
        setpoint: torch.Tensor,
        start: torch.Tensor | None,
        integral: torch.Tensor | None,
        previous: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The controller on plain tensors (used by :meth:`act` and by the batched tuner).

        Args:
            measurement: measured level (m), shape ``(*batch, 1)``.
            setpoint: setpoint (m), same shape.
            start: bool mask, true where the episode starts now (memory cleared); ``None``: none.
            integral: error integral so far (m s), or ``None`` (zero).
            previous: previous error, or previous measurement with
                ``derivative_on_measurement`` (m), or ``None`` (no previous step).

        Returns:
            ``(output, integral, previous)``: the clipped PID output (m^3/s) and the new memory.
        """
        error = setpoint - measurement
        zero = torch.zeros_like(error)
        start = torch.zeros_like(error, dtype=torch.bool) if start is None else start
        integral = zero if integral is None else torch.where(start, zero, integral)
        # An absent previous value means there was no previous step in this episode.
        fresh = torch.ones_like(start) if previous is None else start
        previous = zero if previous is None else previous
        if self.derivative_on_measurement:
            # No previous measurement at the start: take it equal to the current one (D = 0).
            previous = torch.where(fresh, measurement, previous)
            derivative = -(measurement - previous) / self.dt
            remember = measurement
        else:
            # The chapter: prev_error = 0 at the start, hence its derivative kick.
            previous = torch.where(fresh, zero, previous)
            derivative = (error - previous) / self.dt
            remember = error
        output, integral = pid_output(
            error,
            integral,
            derivative,
            kp=_as_gain(self.kp),
            ki=_as_gain(self.ki),
            kd=_as_gain(self.kd),
            dt=self.dt,
            low=self.low,
            high=self.high,
            anti_windup=self.anti_windup,
        )
        return output, integral, remember

    def to_action(self, output: torch.Tensor) -> torch.Tensor:
        """Env action of a PID output (m^3/s, ``(*batch, 1)``): itself, or the nearest rate index."""
        if self.discrete:
            return nearest_index(output[..., 0], self.flow_rates.to(output.device))
        return output

    def _compute(
        self, tensordict: TensorDictBase
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        measurement = tensordict.get("observation")[..., :1]
        setpoint = tensordict.get("setpoint").to(measurement.dtype)
        step_count = tensordict.get("step_count", None)
        start = None if step_count is None else step_count == 0
        integral = tensordict.get(self.integral_key, None)
        previous = tensordict.get(self.previous_key, None)
        return self.control(measurement, setpoint, start, integral, previous)

    def act(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The action for every plant (reads the memory, does not write it)."""
        output, _, _ = self._compute(tensordict)
        return self.to_action(output)

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write ``"action"`` and the updated memory keys into ``tensordict``."""
        output, integral, previous = self._compute(tensordict)
        tensordict.set("action", self.to_action(output))
        tensordict.set(self.integral_key, integral)
        tensordict.set(self.previous_key, previous)
        return tensordict

    def extra_repr(self) -> str:
        def show(g: Gain) -> str:
            return f"{g:.4g}" if isinstance(g, float) else f"tensor{tuple(g.shape)}"

        return (
            f"kp={show(self.kp)}, ki={show(self.ki)}, kd={show(self.kd)}, dt={self.dt}, "
            f"anti_windup={self.anti_windup}, "
            f"derivative_on_measurement={self.derivative_on_measurement}, "
            f"discrete={self.discrete}"
        )


def chapter_pid(env: TankLevelEnv) -> PIDPolicy:
    """The chapter's PID: ``Kp=0.8, Ki=0.1, Kd=0.2``, derivative kick kept, no anti-windup."""
    kp, ki, kd = CHAPTER_GAINS
    return PIDPolicy(env, kp=kp, ki=ki, kd=kd)
