"""Rule-of-thumb PI gains from a simulated step test: Skogestad's SIMC rules.

What a control engineer does with a new loop, done on the :class:`StepModel`:

1. **Operating point.** From the middle of the state box with the measured state at the setpoint,
   the model is run at each of 41 constant actions across the actuator range, then at 41 between
   the best one's neighbours (or at each value of a discrete set), for ``settle_steps`` steps; the
   action whose settled measurement is nearest the setpoint is the operating action ``u0``, its
   settled state the operating state.
2. **Step test.** From there the action is stepped by ``step_size`` of the actuator range (up, or
   down where up is out of range; the next value of a discrete set), and the response of the
   measurement, less the drift at ``u0``, recorded for ``settle_steps`` steps.
3. **First-order-plus-dead-time fit** by the two-point method: the times ``t28`` and ``t63`` at
   which the response reaches 28.3 % and 63.2 % of its final change give ``tau = 1.5 (t63 -
   t28)`` and ``theta = max(t63 - tau, 0)``, the gain ``K = final change / step``. A response still
   moving at the end (more than 5 % of its change over the last tenth) is taken as integrating,
   with slope ``k'`` per unit of action.
4. **SIMC PI** (Skogestad 2003, "Simple analytic rules for model reduction and PID controller
   tuning"), with the sampling's half-step delay added to the dead time (``theta_eff = theta +
   dt / 2``) and the closed-loop time constant ``tau_c`` (default ``theta_eff``, SIMC's "tight"
   choice)::

       Kc = tau / (K (tau_c + theta_eff)),      tau_I = min(tau, 4 (tau_c + theta_eff))
       integrating:  Kc = 1 / (k' (tau_c + theta_eff)),  tau_I = 4 (tau_c + theta_eff)

   returned as ``kp = Kc``, ``ki = Kc / tau_I`` (per s), ``kd = 0``. The signs follow the plant's
   gain, so a reverse-acting loop gets negative gains.

It is a rule of thumb from one operating point of a possibly nonlinear plant: a sound default
``pid`` where the author gives no gains, not a substitute for the tuner.
"""

from __future__ import annotations

import dataclasses

import torch

from rl4eng.control.model import StepModel

__all__ = ["SIMCGains", "StepTest", "simc_gains", "step_test"]

#: constant actions tried across the actuator range for the operating point.
_OPERATING_CANDIDATES = 41


@dataclasses.dataclass(frozen=True)
class StepTest:
    """The first-order-plus-dead-time fit of a simulated step test.

    Attributes:
        gain: the steady-state gain ``K`` (measured unit per actuator unit); for an integrating
            response its slope ``k'`` (per actuator unit per s).
        time_constant: ``tau`` (s; ``inf`` for an integrating response).
        dead_time: ``theta`` (s).
        integrating: the response had not settled by the end of the test.
        operating_action: the action ``u0`` holding the measurement near the setpoint.
        operating_measurement: the settled measurement at ``u0``.
        step: the action step applied (actuator unit, signed).
    """

    gain: float
    time_constant: float
    dead_time: float
    integrating: bool
    operating_action: float
    operating_measurement: float
    step: float


@dataclasses.dataclass(frozen=True)
class SIMCGains:
    """SIMC PI gains and the step test they came from.

    Attributes:
        kp: proportional gain (actuator unit per measured unit).
        ki: integral gain (per s).
        kd: derivative gain (0: SIMC's PI for a first-order plant).
        closed_loop_time: the ``tau_c`` used (s).
        test: the step test.
    """

    kp: float
    ki: float
    kd: float
    closed_loop_time: float
    test: StepTest

    @property
    def gains(self) -> tuple[float, float, float]:
        """``(kp, ki, kd)``."""
        return self.kp, self.ki, self.kd


def _run(model: StepModel, state: torch.Tensor, action: torch.Tensor, steps: int) -> torch.Tensor:
    """States ``(steps + 1, N, n_state)`` under constant actions ``(N, n_action)`` at ``t = 0``."""
    t = torch.zeros(state.shape[0], dtype=torch.int64)
    path = [state]
    for _ in range(steps):
        state, _ = model.step(state, action, t)
        state = state.to(torch.float64)
        path.append(state)
    return torch.stack(path)


def _crossing(response: torch.Tensor, level: float, dt: float) -> float:
    """First time (s) the normalised ``response`` (samples at 0, dt, ...) reaches ``level``."""
    above = (response >= level).nonzero()
    k = int(above[0, 0])
    if k == 0:
        return 0.0
    before, after = float(response[k - 1]), float(response[k])
    return (k - 1 + (level - before) / (after - before)) * dt


def step_test(
    model: StepModel,
    *,
    measured: str,
    setpoint: float,
    dt: float,
    settle_steps: int | None = None,
    step_size: float = 0.1,
) -> StepTest:
    """A simulated open-loop step test of ``model`` at the setpoint (see the module docstring).

    Args:
        model: the plant's one-step model (one actuator; its step at ``t = 0`` is used).
        measured: the measured state's name.
        setpoint: the operating point's measurement (measured unit).
        dt: control period (s).
        settle_steps: steps to settle and to record (default ``4 * model.horizon``).
        step_size: the action step as a share of the actuator range.

    Raises:
        ValueError: an unknown measured state, several actuators, or a measurement the action does
            not move.
    """
    _check_step_model(model, measured)
    index = model.state_names.index(measured)
    steps = 4 * model.horizon if settle_steps is None else int(settle_steps)
    low = model.state_low.to(torch.float64)
    high = model.state_high.to(torch.float64)
    start = (low + high) / 2
    start[index] = float(setpoint)
    candidates, best, settled = _operating_point(model, start, index, setpoint, steps)
    u0, operating = float(candidates[best]), settled[-1, best]
    if model.action_values is not None:
        up = best + 1 < candidates.numel()
        u1 = float(candidates[best + 1] if up else candidates[best - 1])
    else:
        span = float(model.action_high[0] - model.action_low[0])
        u1 = u0 + step_size * span
        if u1 > float(model.action_high[0]):
            u1 = u0 - step_size * span
    actions = torch.tensor([[u0], [u1]], dtype=torch.float64)
    path = _run(model, operating.expand(2, -1).clone(), actions, steps)[:, :, index]
    response = path[:, 1] - path[:, 0]
    step = u1 - u0
    final = float(response[-1])
    if step == 0 or final == 0:
        raise ValueError(
            f"the step test moved {measured} by {final:g} for an action step of {step:g}: the "
            "action does not move the measurement there; give pid gains of your own"
        )
    tail = max(1, steps // 10)
    late_change = float(response[-1] - response[-1 - tail])
    if abs(late_change) > 0.05 * abs(final):
        slope = late_change / (tail * dt) / step
        head = response / final
        return StepTest(
            gain=slope,
            time_constant=float("inf"),
            dead_time=_crossing(head.abs(), 0.05, dt),
            integrating=True,
            operating_action=u0,
            operating_measurement=float(operating[index]),
            step=step,
        )
    normalised = response / final
    t28, t63 = _crossing(normalised, 0.283, dt), _crossing(normalised, 0.632, dt)
    tau = max(1.5 * (t63 - t28), 1e-9)
    return StepTest(
        gain=final / step,
        time_constant=tau,
        dead_time=max(t63 - tau, 0.0),
        integrating=False,
        operating_action=u0,
        operating_measurement=float(operating[index]),
        step=step,
    )


def _check_step_model(model: StepModel, measured: str) -> None:
    if measured not in model.state_names:
        raise ValueError(
            f"measured={measured!r} is not a state of the model: choose from {model.state_names}"
        )
    if model.n_action != 1:
        raise ValueError(f"the SIMC rules are for one actuator, this model has {model.n_action}")


def _operating_point(
    model: StepModel, start: torch.Tensor, index: int, setpoint: float, steps: int
) -> tuple[torch.Tensor, int, torch.Tensor]:
    """The constant action that settles the measurement nearest ``setpoint``: the candidates,
    the best one's index and the settled states of every candidate."""
    if model.action_values is not None:
        candidates = model.action_values[:, 0].to(torch.float64).sort().values
    else:
        candidates = torch.linspace(
            float(model.action_low[0]),
            float(model.action_high[0]),
            _OPERATING_CANDIDATES,
            dtype=torch.float64,
        )
    settled = _run(model, start.expand(candidates.numel(), -1).clone(), candidates[:, None], steps)
    best = int((settled[-1, :, index] - float(setpoint)).abs().argmin())
    if model.action_values is None:
        # A second, finer pass between the neighbours of the best: the operating point within
        # 1/800 of the actuator range.
        near = candidates[max(best - 1, 0)], candidates[min(best + 1, candidates.numel() - 1)]
        candidates = torch.linspace(
            float(near[0]), float(near[1]), _OPERATING_CANDIDATES, dtype=torch.float64
        )
        settled = _run(
            model, start.expand(candidates.numel(), -1).clone(), candidates[:, None], steps
        )
        best = int((settled[-1, :, index] - float(setpoint)).abs().argmin())
    return candidates, best, settled


def simc_gains(
    model: StepModel,
    *,
    measured: str,
    setpoint: float,
    dt: float,
    closed_loop_time: float | None = None,
    **test_options,
) -> SIMCGains:
    """SIMC PI gains from a simulated step test of ``model`` (see the module docstring).

    Args:
        model: the plant's one-step model.
        measured: the measured state's name.
        setpoint: the setpoint (the operating point), measured unit.
        dt: control period (s).
        closed_loop_time: SIMC's ``tau_c`` (s; default the effective dead time, "tight").
        **test_options: ``settle_steps``, ``step_size`` of :func:`step_test`.
    """
    test = step_test(model, measured=measured, setpoint=setpoint, dt=dt, **test_options)
    theta = test.dead_time + dt / 2
    tau_c = theta if closed_loop_time is None else float(closed_loop_time)
    if test.integrating:
        kp = 1.0 / (test.gain * (tau_c + theta))
        integral_time = 4.0 * (tau_c + theta)
    else:
        kp = test.time_constant / (test.gain * (tau_c + theta))
        integral_time = min(test.time_constant, 4.0 * (tau_c + theta))
    return SIMCGains(kp=kp, ki=kp / integral_time, kd=0.0, closed_loop_time=tau_c, test=test)
