"""A batched PID controller for any plant, as a TensorDict policy.

The control law, per plant and step (``e = setpoint - measurement``, control period ``dt``)::

    I  <- I + e dt                                 (frozen while the output winds up, see below)
    d  =  -(y - y_prev) / dt                       (derivative on the measurement, the default)
          or (e - e_prev) / dt                     (on the error: kicks at setpoint steps)
    D  <- D + dt / (T_f + dt) * (d - D)            (first-order filter, time constant T_f)
    u  =  clip(Kp e + Ki I + Kd D, low, high)

* **Filter.** The derivative is low-pass filtered with time constant ``T_f`` (s); the default is
  one control period (``T_f = dt``: each step averages the new derivative with the previous
  filtered one, weight 1/2), enough to take the step-to-step noise out of a measured signal
  without lagging the loop much. ``derivative_filter_time=0`` is the unfiltered derivative.
* **Anti-windup** by conditional integration (clamping): where the unclipped output saturates in
  the direction the integral would push it further (``u > high`` with ``Ki e > 0``, or
  ``u < low`` with ``Ki e < 0``), the integral is left unchanged. It works for reverse-acting
  loops (negative gains, e.g. cooling) as it reads the sign of ``Ki e``.
* **Output limits** from the env's action spec: a continuous action is clipped to its bounds; a
  discrete one is the index of the nearest of ``env.action_values`` (after clipping to their
  range, which leaves the nearest value unchanged and makes the saturation test meaningful).
* **Memory** in the tensordict, under root keys ``"<prefix>_integral"``,
  ``"<prefix>_prev_measurement"`` (or ``"<prefix>_prev_error"``) and, when filtered,
  ``"<prefix>_derivative"`` (each ``(*batch, 1)``), which ``step_mdp(..., keep_other=True)``
  carries to the next step. Where ``step_count == 0`` (an episode starts) or a key is absent the
  memory is cleared, so partial resets and many plants need no extra care. At an episode start
  the derivative on the measurement is 0; on the error it is ``e / dt`` (``e_prev = 0``).

Gains may be floats or tensors of the batch shape (one gain per plant), so a tuner simulates
many candidates in one batched rollout (:mod:`rl4eng.control.tuning`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal, NamedTuple

import torch
from tensordict import TensorDictBase

from rl4eng.policy import FixedPolicy

__all__ = ["PID", "Gain", "Measured", "PIDMemory", "nearest_index", "pid_output"]

Gain = float | torch.Tensor
#: a tensordict key (``"temperature"``) or an entry of a vector key (``("observation", 0)``).
Measured = str | tuple[str, int]


def nearest_index(value: torch.Tensor, levels: torch.Tensor) -> torch.Tensor:
    """Index of the entry of ``levels`` nearest to each ``value`` (ties go to the lower index).

    Args:
        value: any shape ``(...)``.
        levels: 1-D tensor of the admissible values (e.g. a discrete actuator's settings).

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

    This is the only copy of the control law: :class:`PID` and the batched tuners call it.

    Args:
        error: setpoint minus measurement (the measurement's unit).
        integral: integral of the error up to the previous step (unit s).
        derivative: the derivative term's signal (unit/s), filtered or not.
        kp: proportional gain (actuator unit per measurement unit), a float or a tensor
            broadcastable to ``error``; negative for a reverse-acting loop.
        ki: integral gain (actuator unit per unit s).
        kd: derivative gain (actuator unit per unit/s).
        dt: control period (s).
        low: lower actuator limit.
        high: upper actuator limit.
        anti_windup: conditional integration: where the unclipped output saturates in the
            direction the integral would push it further (``u > high`` with ``Ki e > 0``, or
            ``u < low`` with ``Ki e < 0``), the integral is left unchanged.

    Returns:
        ``(output, integral)``: the clipped output and the updated integral.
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


class PIDMemory(NamedTuple):
    """A PID's per-plant memory between steps (each ``(*batch, 1)``, ``None``: none yet).

    Attributes:
        integral: integral of the error (unit s).
        previous: the previous measurement (derivative on the measurement) or error.
        derivative: the filtered derivative (unit/s; ``None`` when unfiltered).
    """

    integral: torch.Tensor | None = None
    previous: torch.Tensor | None = None
    derivative: torch.Tensor | None = None


class PID(FixedPolicy):
    """A batched PID controller of one measured entry with one actuator (see the module docstring;
    on a plant of several, the others held: ``actuator`` and ``hold``).

    Reads the measured entry, the setpoint (a key, or a fixed number) and ``"step_count"``;
    writes ``"action"`` (continuous: ``(*batch, 1)`` in the action spec's dtype; discrete: the
    int64 index ``(*batch,)`` of the nearest action value) and its memory keys.

    Args:
        env: the env whose action spec (bounds or discrete set), ``dt`` and batch it runs on
            (the policy works at every batch size).
        measured: the measured entry: a key holding ``(*batch, 1)`` or ``(*batch,)`` (e.g.
            ``"temperature"``) or ``(key, index)`` for one entry of a vector (e.g.
            ``("observation", 0)``).
        setpoint: a key (``"setpoint"``) or a fixed value in the measurement's unit.
        kp: proportional gain: float, or a tensor of the batch shape for one gain per plant.
        ki: integral gain (per s), float or per-plant tensor.
        kd: derivative gain (s), float or per-plant tensor.
        anti_windup: conditional integration while the output saturates (default on).
        derivative: ``"measurement"`` (no kick at setpoint steps, the default) or ``"error"``.
        derivative_filter_time: time constant ``T_f`` (s) of the derivative's first-order filter
            (default ``dt``; 0: unfiltered).
        dt: control period in s (default ``env.dt``).
        low: lower actuator limit (default: from the env's action spec or action values).
        high: upper actuator limit (likewise).
        action_values: the physical values of a discrete action set (default
            ``env.action_values``), ``(K,)`` or ``(K, 1)``.
        memory_prefix: prefix of the tensordict keys holding the memory (distinct PIDs on one
            tensordict need distinct prefixes).
        actuator: on a plant of several actuators, the index of the one the PID drives.
        hold: on a plant of several actuators, the value of each (in action order; the driven
            one's entry is ignored) held while the PID drives ``actuator``. A discrete plant
            holds each at its level nearest that value.

    Raises:
        ValueError: an env without ``dt`` (and no ``dt`` given), an action of several entries
            without ``hold``, a discrete env without action values, or a bad option (the
            message says which).
    """

    def __init__(
        self,
        env,
        *,
        measured: Measured,
        setpoint: str | float = "setpoint",
        kp: Gain,
        ki: Gain = 0.0,
        kd: Gain = 0.0,
        anti_windup: bool = True,
        derivative: Literal["measurement", "error"] = "measurement",
        derivative_filter_time: float | None = None,
        dt: float | None = None,
        low: float | None = None,
        high: float | None = None,
        action_values: Sequence[float] | torch.Tensor | None = None,
        memory_prefix: str = "pid",
        actuator: int = 0,
        hold: Sequence[float] | None = None,
    ) -> None:
        if derivative not in ("measurement", "error"):
            raise ValueError(
                f"derivative={derivative!r} is invalid: choose 'measurement' or 'error'"
            )
        dt = getattr(env, "dt", None) if dt is None else dt
        if dt is None or not float(dt) > 0:
            raise ValueError(
                f"PID needs the control period: dt={dt!r}; pass dt=<seconds per step> (> 0)"
            )
        self.measured_key, self.measured_index = _parse_measured(measured)
        in_keys = [self.measured_key, "step_count"]
        if isinstance(setpoint, str):
            in_keys.insert(1, setpoint)
        super().__init__(in_keys)
        self.measured = measured
        self.setpoint = setpoint if isinstance(setpoint, str) else float(setpoint)
        self.kp, self.ki, self.kd = kp, ki, kd
        self.anti_windup = bool(anti_windup)
        self.derivative = derivative
        self.dt = float(dt)
        filter_time = self.dt if derivative_filter_time is None else float(derivative_filter_time)
        if filter_time < 0:
            raise ValueError(
                f"derivative_filter_time={derivative_filter_time!r} is invalid: it must be >= 0"
            )
        self.derivative_filter_time = filter_time
        #: the filter's weight of the new derivative: dt / (T_f + dt) (1: unfiltered).
        self.filter_weight = self.dt / (filter_time + self.dt)
        default_low, default_high = self._actuator(env, action_values, int(actuator), hold)
        self.low = default_low if low is None else float(low)
        self.high = default_high if high is None else float(high)
        if not self.low <= self.high:
            raise ValueError(f"PID limits low={self.low} > high={self.high}: give low <= high")
        self.integral_key = f"{memory_prefix}_integral"
        second = "prev_measurement" if derivative == "measurement" else "prev_error"
        self.previous_key = f"{memory_prefix}_{second}"
        self.memory_keys = [self.integral_key, self.previous_key]
        self.filtered = self.filter_weight != 1.0
        self.derivative_key = f"{memory_prefix}_derivative"
        if self.filtered:
            self.memory_keys.append(self.derivative_key)
        self.out_keys = ["action", *self.memory_keys]

    def _actuator(self, env, action_values, actuator: int, hold) -> tuple[float, float]:
        """The action's kind and values from the env's action spec; the driven actuator's
        default limits (and, on a plant of several, the others' held values)."""
        spec = env.action_spec
        self.discrete = not spec.dtype.is_floating_point
        self.action_dtype = spec.dtype
        #: the index of each value the PID chooses from in the env's discrete action set.
        self.action_index = None
        self.held = None
        if self.discrete:
            values = getattr(env, "action_values", None) if action_values is None else action_values
            if values is None:
                raise ValueError(
                    f"the {getattr(env, 'name', 'env')} plant has discrete actions but no "
                    "action_values: pass action_values=<the physical value of each action>"
                )
            values = torch.as_tensor(values, dtype=torch.float32)
            if values.dim() == 2 and values.shape[-1] > 1:
                held = self._held(values.shape[-1], actuator, hold)
                # The actions whose other actuators sit at their levels nearest the held values.
                others = [i for i in range(values.shape[-1]) if i != actuator]
                keep = torch.ones(len(values), dtype=torch.bool)
                for i in others:
                    levels = values[:, i].unique()
                    level = levels[(levels - held[i]).abs().argmin()]
                    keep &= values[:, i] == level
                self.action_index = keep.nonzero()[:, 0]
                values = values[keep, actuator]
            values = values.reshape(-1).clone()
            self.action_values = values
            # Saturation (for the anti-windup) happens at the extreme values; clipping to them
            # first leaves the nearest value unchanged.
            default_low, default_high = float(values.min()), float(values.max())
        else:
            space = spec.space
            n = spec.shape[-1]  # the bounds of one plant's action
            low, high = space.low.reshape(-1, n)[0].cpu(), space.high.reshape(-1, n)[0].cpu()
            if n == 1 and actuator != 0:
                raise ValueError(f"actuator={actuator} is invalid: the action has 1 entry")
            if n > 1:
                held = self._held(n, actuator, hold)
                self.held = torch.maximum(torch.minimum(held, high), low)
                self.actuator = actuator
            self.action_values = None
            default_low, default_high = float(low[actuator]), float(high[actuator])
        return default_low, default_high

    @staticmethod
    def _held(n: int, actuator: int, hold) -> torch.Tensor:
        """The held values of a plant of ``n`` actuators, checked."""
        if hold is None:
            raise ValueError(
                f"PID drives one actuator, the env's action has {n} entries: pass "
                f"actuator=<the driven one's index> and hold=<a value for each of the {n}> "
                "(the others are held there), or write a policy of your own"
            )
        if not 0 <= actuator < n:
            raise ValueError(f"actuator={actuator} is invalid: the action has {n} entries")
        held = torch.as_tensor(hold, dtype=torch.float32).reshape(-1)
        if held.numel() != n:
            raise ValueError(
                f"hold has {held.numel()} values, the action has {n} entries: give one per entry"
            )
        return held

    # ------------------------------------------------------------------ the law on tensors
    def step_law(
        self,
        measurement: torch.Tensor,
        setpoint: torch.Tensor | float,
        start: torch.Tensor | None,
        memory: PIDMemory | None = None,
    ) -> tuple[torch.Tensor, PIDMemory]:
        """The controller on plain tensors (used by :meth:`act` and by batched simulations).

        Args:
            measurement: the measured value, ``(*batch, 1)``.
            setpoint: the setpoint, same shape (or a number).
            start: bool mask, true where the episode starts now (memory cleared); ``None``: none.
            memory: the memory of the previous step (``None``: the first step).

        Returns:
            ``(output, memory)``: the clipped PID output (the actuator's physical value) and the
            new memory.
        """
        memory = PIDMemory() if memory is None else memory
        if not isinstance(setpoint, torch.Tensor):
            setpoint = torch.full_like(measurement, float(setpoint))
        error = setpoint - measurement
        zero = torch.zeros_like(error)
        start = torch.zeros_like(error, dtype=torch.bool) if start is None else start
        integral = zero if memory.integral is None else torch.where(start, zero, memory.integral)
        # An absent previous value means there was no previous step in this episode.
        fresh = torch.ones_like(start) if memory.previous is None else start
        previous = zero if memory.previous is None else memory.previous
        if self.derivative == "measurement":
            # No previous measurement at the start: take it equal to the current one (d = 0).
            previous = torch.where(fresh, measurement, previous)
            raw_derivative = -(measurement - previous) / self.dt
            remember = measurement
        else:
            # e_prev = 0 at the start, hence the derivative kick of a PID on the error.
            previous = torch.where(fresh, zero, previous)
            raw_derivative = (error - previous) / self.dt
            remember = error
        filtered = None
        if self.filtered:
            before = zero if memory.derivative is None else memory.derivative
            before = torch.where(fresh, zero, before)
            filtered = before + self.filter_weight * (raw_derivative - before)
            raw_derivative = filtered
        output, integral = pid_output(
            error,
            integral,
            raw_derivative,
            kp=_as_gain(self.kp),
            ki=_as_gain(self.ki),
            kd=_as_gain(self.kd),
            dt=self.dt,
            low=self.low,
            high=self.high,
            anti_windup=self.anti_windup,
        )
        return output, PIDMemory(integral, remember, filtered)

    def to_action(self, output: torch.Tensor) -> torch.Tensor:
        """Env action of a PID output (``(*batch, 1)``): itself (beside the held actuators), or
        the nearest value's index."""
        if self.discrete:
            index = nearest_index(output[..., 0], self.action_values.to(output.device))
            if self.action_index is not None:
                index = self.action_index.to(output.device)[index]
            return index
        if self.held is not None:
            full = self.held.to(output.device, output.dtype).expand(*output.shape[:-1], -1)
            full = full.clone()
            full[..., self.actuator] = output[..., 0]
            output = full
        return output.to(self.action_dtype)

    # ------------------------------------------------------------------ the policy
    def read_measurement(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The measured entry of ``tensordict``, ``(*batch, 1)``."""
        value = tensordict.get(self.measured_key)
        if self.measured_index is not None:
            return value[..., self.measured_index : self.measured_index + 1]
        if value.shape == tensordict.batch_size:
            return value.unsqueeze(-1)
        if value.shape[-1] != 1:
            raise ValueError(
                f"PID measured={self.measured_key!r} holds {value.shape[-1]} entries per plant: "
                f"name one, e.g. measured=({self.measured_key!r}, 0)"
            )
        return value

    def _compute(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, PIDMemory]:
        measurement = self.read_measurement(tensordict)
        setpoint = self.setpoint
        if isinstance(setpoint, str):
            setpoint = tensordict.get(setpoint).to(measurement.dtype)
            setpoint = setpoint.reshape(measurement.shape)
        step_count = tensordict.get("step_count", None)
        start = None if step_count is None else step_count.reshape(measurement.shape) == 0
        memory = PIDMemory(
            tensordict.get(self.integral_key, None),
            tensordict.get(self.previous_key, None),
            tensordict.get(self.derivative_key, None) if self.filtered else None,
        )
        return self.step_law(measurement, setpoint, start, memory)

    def act(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The action for every plant (reads the memory, does not write it)."""
        output, _ = self._compute(tensordict)
        return self.to_action(output)

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write ``"action"`` and the updated memory keys into ``tensordict``."""
        output, memory = self._compute(tensordict)
        tensordict.set("action", self.to_action(output))
        tensordict.set(self.integral_key, memory.integral)
        tensordict.set(self.previous_key, memory.previous)
        if self.filtered:
            tensordict.set(self.derivative_key, memory.derivative)
        return tensordict

    def extra_repr(self) -> str:
        def show(g: Gain) -> str:
            return f"{g:.4g}" if isinstance(g, float) else f"tensor{tuple(g.shape)}"

        return (
            f"measured={self.measured!r}, kp={show(self.kp)}, ki={show(self.ki)}, "
            f"kd={show(self.kd)}, dt={self.dt}, anti_windup={self.anti_windup}, "
            f"derivative={self.derivative!r}, filter_time={self.derivative_filter_time}, "
            f"discrete={self.discrete}"
        )


def _parse_measured(measured: Measured) -> tuple[str, int | None]:
    if isinstance(measured, str):
        return measured, None
    if (
        isinstance(measured, tuple)
        and len(measured) == 2
        and isinstance(measured[0], str)
        and isinstance(measured[1], int)
    ):
        return measured[0], int(measured[1])
    raise ValueError(
        f"measured={measured!r} is invalid: give a key ('temperature') or (key, index) "
        "(('observation', 0))"
    )
