"""PID control of the tank level: two instances of the generic :class:`~rl4eng.control.pid.PID`.

* the **chapter's PID** (section "Comparison: RL vs PID Control"): ``Kp = 0.8, Ki = 0.1,
  Kd = 0.2``, the derivative taken on the error with ``prev_error = 0`` at the episode start (so
  the first step has the chapter's *derivative kick*), no anti-windup, output clipped to
  ``[0, max_inflow]``;
* the **tuned PID**: conditional-integration anti-windup and the derivative taken on the
  measurement (no kick at the start or at setpoint steps), with gains found by
  :func:`rl4eng.plants.tank.tuning.tune_pid`.

Both read the measured level ``observation[..., 0]`` and take the derivative unfiltered (as the
chapter does). The per-plant memory (integral, previous error or previous measurement) lives in
the tensordict under root keys ``"<prefix>_integral"`` and ``"<prefix>_prev_error"`` /
``"<prefix>_prev_measurement"`` (shape ``(*batch, 1)``), which ``step_mdp(..., keep_other=True)``
carries to the next step. Where ``step_count == 0`` (episode start) or the key is absent, the
memory is cleared, so partial resets need no extra care.
"""

from __future__ import annotations

import torch

from rl4eng.control.pid import PID, Gain, PIDMemory, nearest_index, pid_output
from rl4eng.plants.tank.env import TankLevelEnv

__all__ = [
    "CHAPTER_GAINS",
    "PIDPolicy",
    "chapter_pid",
    "nearest_index",
    "pid_output",
]

#: the chapter's hand-tuned gains ``(Kp, Ki, Kd)``.
CHAPTER_GAINS = (0.8, 0.1, 0.2)


class PIDPolicy(PID):
    """A batched PID controller of :class:`~rl4eng.plants.tank.env.TankLevelEnv`.

    Reads the measured level ``observation[..., 0]`` (m), the ``"setpoint"`` (m) and
    ``"step_count"``; writes ``"action"`` (continuous: inflow in m^3/s, float ``(*batch, 1)``;
    discrete: the index of the flow rate nearest to the PID output, int64 ``(*batch,)``) and its
    memory keys. The derivative is unfiltered.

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
        discrete = env.action_mode == "discrete"
        super().__init__(
            env,
            measured=("observation", 0),
            setpoint="setpoint",
            kp=kp,
            ki=ki,
            kd=kd,
            anti_windup=anti_windup,
            derivative="measurement" if derivative_on_measurement else "error",
            derivative_filter_time=0.0,
            dt=dt,
            # The env's own bounds as floats (the action spec holds them in float32).
            low=None if discrete else 0.0,
            high=None if discrete else float(env.max_inflow),
            action_values=env.flow_rates if discrete else None,
            memory_prefix=memory_prefix,
        )
        self.derivative_on_measurement = bool(derivative_on_measurement)
        self.flow_rates = env.flow_rates.clone()

    def control(
        self,
        measurement: torch.Tensor,
        setpoint: torch.Tensor,
        start: torch.Tensor | None,
        integral: torch.Tensor | None,
        previous: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The controller on plain tensors (used by the batched tuner).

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
        output, memory = self.step_law(measurement, setpoint, start, PIDMemory(integral, previous))
        return output, memory.integral, memory.previous


def chapter_pid(env: TankLevelEnv) -> PIDPolicy:
    """The chapter's PID: ``Kp=0.8, Ki=0.1, Kd=0.2``, derivative kick kept, no anti-windup."""
    kp, ki, kd = CHAPTER_GAINS
    return PIDPolicy(env, kp=kp, ki=ki, kd=kd)
