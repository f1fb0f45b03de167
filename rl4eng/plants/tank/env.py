"""Tank level control: keep the liquid level at a setpoint with the inlet flow.

The chapter's plant (section "Example 2: Tank Level Control")::

    dh/dt = (F_in - k * sqrt(h)) / A          integrated by explicit Euler with step dt

with A = 1 m^2, k = 0.5 m^2.5/s, dt = 0.5 s, setpoint 5 m, 100 steps per episode, initial level
uniform in [1, 9] m and reward ``-(h - setpoint)^2 - 0.01 * F_in^2`` computed on the level
*after* the step.

Choices where the chapter is silent or disagrees with itself:

* **Level clipping.** The chapter's tabular class clips the level at 0 only, its Gymnasium class at
  [0, 10]. We clip at ``[0, level_max]`` (10 m by default): the tank overflows at its rim. From the
  default starts no sensible controller reaches the rim, so the chapter's numbers are unchanged.
* **Actions.** ``action_mode="continuous"``: inflow in ``[0, max_inflow]`` m^3/s, clipped to those
  bounds. ``action_mode="discrete"``: an index into ``flow_rates`` (the chapter's five rates).
* **Tabular state.** The chapter's binning ``int(h / 10 * (n_bins - 1))`` of the clipped level.

Engineering extras (all off by default): Gaussian measurement noise on the observed level (the
reward and dynamics use the true level), a Gaussian inflow disturbance added to the commanded
inflow (the actual inflow is clipped at 0), and setpoint steps ``[[step, value], ...]``.

**Conditions as distributions** (all off by default, see ``env=tank_varying``): each ``*_range``
``[low, high]`` draws that quantity per plant and per episode, uniformly, from the env's own
generator (on partial resets too, for the reset plants only): the setpoint, the outlet
coefficient, the area, the measurement noise std and the inflow disturbance std; with
``setpoint_step_share`` that share of the episodes has one setpoint step, at a step drawn in
``setpoint_step_window``, to a setpoint drawn from ``setpoint_range``. A drawn quantity is a tensor
of the batch shape (``drawn_<name>``) and part of the plant state a checkpoint saves.

**What a real controller observes**: with ``history_length = H > 0`` the observation also holds
the last H measurements (as the changes since each) and the last H commanded inflows, enough to
infer the plant it is on; with ``observer=True`` it also holds what the offset-free MPC's Kalman
filter (:class:`~rl4eng.plants.tank.estimator.LevelDisturbanceFilter`) makes of the measurements
and the commanded inflows alone: the filtered error, the estimated extra inflow of the nominal
model and the steady-state inflow that implies (a real controller can run that filter: it is
computed from measurements and actions only, not an oracle). The hidden parameters (outlet
coefficient, area, noise levels) are observed only with ``oracle_observation=True``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import torch
from torchrl.data import Bounded, Categorical, Composite, Unbounded

from rl4eng.plants.env import EngineeringEnv, check_range
from rl4eng.plants.params import Param
from rl4eng.plants.tank.estimator import (
    NOMINAL_AREA,
    NOMINAL_OUTLET_COEFFICIENT,
    OBSERVER_COVARIANCES,
    LevelDisturbanceFilter,
)
from rl4eng.plants.tank.physics import tank_dynamics

__all__ = [
    "DEFAULT_FLOW_RATES",
    "HIDDEN_PARAMETERS",
    "PLANT_KEYS",
    "TankLevelEnv",
    "steady_state_inflow",
    "tank_dynamics",
]

DEFAULT_FLOW_RATES = (0.0, 0.5, 1.0, 1.5, 2.0)
#: the parameters a real controller does not observe (``oracle_observation`` adds them).
HIDDEN_PARAMETERS = (
    "outlet_coefficient",
    "area",
    "measurement_noise_std",
    "inflow_disturbance_std",
)
#: the oracle keys a tank with drawn quantities writes (what the optimum reads, with ``level``).
PLANT_KEYS = (
    "outlet_coefficient",
    "area",
    "inflow_disturbance_std",
    "setpoint_step_at",
    "setpoint_after_step",
)


def _check_interval(name: str, value: Sequence[float] | None) -> tuple[float, float] | None:
    """``(low, high)`` of a ``*_range`` parameter (``None`` when not given), in order (the
    table checks each bound)."""
    if value is None:
        return None
    bounds = tuple(float(v) for v in value)
    if len(bounds) != 2 or not bounds[0] <= bounds[1]:
        raise ValueError(f"{name}={list(value)!r} is invalid: give [low, high] with low <= high")
    return bounds


def _check_together(params: dict) -> tuple[tuple[float, ...], list[float], dict, tuple[int, ...]]:
    """The rules between the tank's parameters (each one alone is checked by its table).

    Returns the flow rates, the setpoint at each step, the drawn ranges and the step window.
    """
    p = params
    setpoint, level_max, max_steps = p["setpoint"], p["level_max"], p["max_steps"]
    setpoint_steps, setpoint_step_share = p["setpoint_steps"], p["setpoint_step_share"]
    setpoint_step_window = p["setpoint_step_window"]
    check_range("setpoint", setpoint, 0.0, level_max, low_open=True)
    check_range("init_level_low", p["init_level_low"], 0.0, level_max)
    check_range("init_level_high", p["init_level_high"], p["init_level_low"], level_max)
    flow_rates = tuple(float(f) for f in p["flow_rates"])
    if not flow_rates:
        raise ValueError("flow_rates=[] is invalid: give at least one flow rate")
    if p["action_mode"] == "discrete":
        # Only the discrete actions are flow_rates; a continuous tank's bound is max_inflow
        # alone (so max_inflow=1.8 does not have to drop the default rate 2.0).
        for rate in flow_rates:
            check_range("flow_rates[i]", rate, 0.0, p["max_inflow"])
    schedule = _setpoint_schedule(setpoint, setpoint_steps, int(max_steps), level_max)
    ranges = {
        name: _check_interval(f"{name}_range", params[f"{name}_range"])
        for name in (
            "setpoint",
            "outlet_coefficient",
            "area",
            "measurement_noise_std",
            "inflow_disturbance_std",
        )
    }
    if ranges["setpoint"] is not None:
        check_range("setpoint_range", ranges["setpoint"][1], 0.0, level_max, low_open=True)
    window = tuple(int(w) for w in setpoint_step_window)
    if len(window) != 2 or (
        setpoint_step_share > 0 and not 1 <= window[0] <= window[1] <= max_steps
    ):
        raise ValueError(
            f"setpoint_step_window={list(setpoint_step_window)!r} is invalid: give [first, "
            f"last] steps with 1 <= first <= last <= max_steps={max_steps}"
        )
    if ranges["setpoint"] is not None and setpoint_steps:
        raise ValueError(
            "setpoint_steps and setpoint_range are both given: a drawn setpoint steps with "
            "setpoint_step_share; drop one of them"
        )
    if setpoint_step_share > 0 and ranges["setpoint"] is None:
        raise ValueError(
            f"setpoint_step_share={setpoint_step_share!r} needs setpoint_range (the step's "
            "new setpoint is drawn from it): give env.setpoint_range=[low,high]"
        )
    return flow_rates, schedule, ranges, window


def _setpoint_schedule(
    setpoint: float, steps: Sequence[Sequence[float]], max_steps: int, level_max: float
) -> list[float]:
    """The setpoint in force at each step ``0..max_steps`` of ``setpoint_steps``, checked."""
    schedule = [float(setpoint)] * (max_steps + 1)
    for entry in steps:
        pair = isinstance(entry, (list, tuple)) and len(entry) == 2
        numbers = pair and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in entry
        )
        # A step of 50.5 is refused, not cut to 50 without a word.
        if not numbers or float(entry[0]) != int(entry[0]):
            raise ValueError(
                f"setpoint_steps entry {entry!r} is invalid: give [step, value] pairs with a "
                "whole step number, e.g. env.setpoint_steps=[[50,6.0]]"
            )
        step, value = int(entry[0]), float(entry[1])
        check_range("setpoint_steps step", step, 0, max_steps)
        check_range("setpoint_steps value", value, 0.0, level_max, low_open=True)
        schedule[step:] = [value] * (len(schedule) - step)
    return schedule


#: batch size from which the observation is written column by column (see ``_observation``).
_COLUMNS_MIN_NUMEL = 1024
#: batch size from which discrete actions are mapped to flow rates with ``index_select``.
_GATHER_MIN_NUMEL = 4096


class TankLevelEnv(EngineeringEnv):
    """Batched tank level control (see the module docstring for the physics and the choices).

    Keys: ``observation`` = [measured level, measured level - setpoint, setpoint], then (with
    ``history_length = H``) the change of the measurement since each of the H previous ones
    (``y_t - y_{t-i}``, m, newest first) and the H previous commanded inflows (m^3/s, newest
    first), then (with ``observer``) the Kalman filter's [filtered level - setpoint (m),
    estimated extra inflow (m^3/s), steady-state inflow of the model at the setpoint (m^3/s)],
    then (with ``oracle_observation``) the hidden
    parameters [outlet coefficient, area, measurement noise std, inflow disturbance std];
    ``state`` = level bin; ``level`` = true level (m); ``setpoint`` (m); ``step_count``. When a
    quantity is drawn per episode, the oracle keys ``outlet_coefficient``, ``area``,
    ``inflow_disturbance_std``, ``setpoint_step_at`` and ``setpoint_after_step`` (shape
    ``(*batch, 1)``) say which plant each one is, for the optimum (agents read ``observation``).

    The keyword arguments, with their units and allowed ranges, are :attr:`parameters` (the
    ``Args:`` below is made from it); the defaults are the signature's.
    """

    name = "tank"
    plant_state_keys = ("level", "measured_level")
    parameters = {
        "setpoint": Param(doc="target level in m, at most ``level_max``", gt=0.0),
        "area": Param(doc="cross-sectional area A in m^2", gt=0.0),
        "outlet_coefficient": Param(doc="outlet coefficient k in m^2.5/s", gt=0.0),
        "dt": Param(doc="integration step in s", gt=0.0),
        "max_steps": Param(doc="episode length in steps", gt=0),
        "level_max": Param(
            doc="tank height in m; the level is clipped to ``[0, level_max]``",
            gt=0.0,
        ),
        "init_level_low": Param(
            doc="lower end of the uniform initial level (m), at most ``level_max``",
            low=0.0,
        ),
        "init_level_high": Param(
            doc="upper end of the uniform initial level (m), in ``[init_level_low, level_max]``",
            low=0.0,
        ),
        "action_mode": Param(
            doc='``"continuous"`` inflow or ``"discrete"`` index into ``flow_rates``',
        ),
        "flow_rates": Param(
            doc="the discrete inflows in m^3/s (non-empty; in discrete mode each in ``[0, "
            "max_inflow]``; unused in continuous mode)",
        ),
        "max_inflow": Param(doc="upper bound of the continuous inflow in m^3/s", gt=0.0),
        "inflow_penalty": Param(doc="weight of ``F_in^2`` in the reward", low=0.0),
        "n_level_bins": Param(doc="number of tabular level bins", low=2),
        "measurement_noise_std": Param(
            doc="std of the Gaussian noise on the observed level in m",
            low=0.0,
        ),
        "inflow_disturbance_std": Param(
            doc="std of the Gaussian disturbance on the inflow in m^3/s",
            low=0.0,
        ),
        "setpoint_steps": Param(
            doc="``[[step, value], ...]``: from ``step`` on, the setpoint is ``value`` (m; step "
            "in ``[0, max_steps]``, value in ``(0, level_max]``)",
        ),
        "setpoint_range": Param(
            doc="``[low, high]`` (m): the setpoint drawn per episode (``None``: fixed), at most "
            "``level_max``",
            gt=0.0,
        ),
        "outlet_coefficient_range": Param(
            doc="``[low, high]`` (m^2.5/s): the outlet coefficient drawn per episode",
            gt=0.0,
        ),
        "area_range": Param(doc="``[low, high]`` (m^2): the area drawn per episode", gt=0.0),
        "measurement_noise_std_range": Param(
            doc="``[low, high]`` (m): the measurement noise std per episode",
            low=0.0,
        ),
        "inflow_disturbance_std_range": Param(
            doc="``[low, high]`` (m^3/s): the disturbance std per episode",
            low=0.0,
        ),
        "setpoint_step_share": Param(
            doc="share of the episodes with one setpoint step, to a setpoint drawn from "
            "``setpoint_range`` (which it needs)",
            low=0.0,
            high=1.0,
        ),
        "setpoint_step_window": Param(
            doc="``[first, last]``: the step at which it happens, uniform (``1 <= first <= last "
            "<= max_steps``)",
        ),
        "history_length": Param(doc="previous measurements and inflows in the observation", low=0),
        "observer": Param(
            doc="also observe the estimate of the offset-free MPC's Kalman filter, run on the "
            "measurements and commanded inflows with the nominal model (outlet coefficient "
            "0.5, area 1 m^2) and :data:`~rl4eng.plants.tank.estimator.OBSERVER_COVARIANCES`:"
            " not an oracle (it reads nothing a real controller could not)",
        ),
        "oracle_observation": Param(
            doc="also observe the hidden plant parameters (an oracle, not a real controller: "
            "results of an agent trained so carry ``_oracle`` in its name)",
        ),
    }

    def __init__(
        self,
        *,
        setpoint: float = 5.0,
        area: float = 1.0,
        outlet_coefficient: float = 0.5,
        dt: float = 0.5,
        max_steps: int = 100,
        level_max: float = 10.0,
        init_level_low: float = 1.0,
        init_level_high: float = 9.0,
        action_mode: Literal["continuous", "discrete"] = "continuous",
        flow_rates: Sequence[float] = DEFAULT_FLOW_RATES,
        max_inflow: float = 2.0,
        inflow_penalty: float = 0.01,
        n_level_bins: int = 20,
        measurement_noise_std: float = 0.0,
        inflow_disturbance_std: float = 0.0,
        setpoint_steps: Sequence[Sequence[float]] = (),
        setpoint_range: Sequence[float] | None = None,
        outlet_coefficient_range: Sequence[float] | None = None,
        area_range: Sequence[float] | None = None,
        measurement_noise_std_range: Sequence[float] | None = None,
        inflow_disturbance_std_range: Sequence[float] | None = None,
        setpoint_step_share: float = 0.0,
        setpoint_step_window: Sequence[int] = (20, 80),
        history_length: int = 0,
        observer: bool = False,
        oracle_observation: bool = False,
        **kwargs,
    ) -> None:
        params = {k: v for k, v in locals().items() if k not in ("self", "kwargs", "__class__")}
        self.check_parameters(params)
        flow_rates, schedule, ranges, window = _check_together(params)

        self.setpoint = float(setpoint)
        self.area = float(area)
        self.outlet_coefficient = float(outlet_coefficient)
        self.dt = float(dt)
        self.max_steps = int(max_steps)
        self.level_max = float(level_max)
        self.init_level_low = float(init_level_low)
        self.init_level_high = float(init_level_high)
        self.action_mode = action_mode
        self.flow_rates_list = flow_rates
        self.max_inflow = float(max_inflow)
        self.inflow_penalty = float(inflow_penalty)
        self.n_level_bins = int(n_level_bins)
        self.measurement_noise_std = float(measurement_noise_std)
        self.inflow_disturbance_std = float(inflow_disturbance_std)
        #: quantity -> (low, high) of the ones drawn per episode (the training distribution).
        self.ranges = {name: r for name, r in ranges.items() if r is not None}
        self.setpoint_step_share = float(setpoint_step_share)
        self.setpoint_step_window = window
        self.history_length = int(history_length)
        self.observer = bool(observer)
        self.oracle_observation = bool(oracle_observation)
        super().__init__(params=params, **kwargs)
        self._allocate(schedule, flow_rates)

    def _allocate(self, schedule: list[float], flow_rates: tuple[float, ...]) -> None:
        """The env's tensors: the setpoint schedule, the flow rates and the plant state."""
        #: setpoint in force at each step, shape ``(max_steps + 1,)``.
        self.setpoint_schedule = torch.tensor(schedule, device=self.device)
        # Without setpoint steps every plant reads the same setpoint: a torch.full of it is the
        # same tensor as the gather from the schedule at a fraction of the cost (index is slow).
        self._fixed_setpoint = float(self.setpoint_schedule[0]) if len(set(schedule)) == 1 else None
        self.flow_rates = torch.tensor(flow_rates, device=self.device)
        self.level = torch.zeros(self.batch_size, device=self.device)
        self.measured_level = torch.zeros(self.batch_size, device=self.device)
        keys = ["level", "measured_level"]
        if self.history_length:
            shape = (*self.batch_size, self.history_length)
            self.measurement_history = torch.zeros(shape, device=self.device)
            self.inflow_history = torch.zeros(shape, device=self.device)
            keys += ["measurement_history", "inflow_history"]
        if self.observer:
            #: the controller-side estimator (nominal model; the one copy the MPC uses too).
            self.filter = LevelDisturbanceFilter(
                area=NOMINAL_AREA,
                outlet_coefficient=NOMINAL_OUTLET_COEFFICIENT,
                dt=self.dt,
                level_max=self.level_max,
                **OBSERVER_COVARIANCES,
            )
            self.observer_state = torch.zeros((*self.batch_size, 2), device=self.device)
            self.observer_covariance = torch.zeros((*self.batch_size, 3), device=self.device)
            keys += ["observer_state", "observer_covariance"]
        # The drawn quantities are plant state: an exact resume must restore them.
        for name in self.ranges:
            setattr(self, f"drawn_{name}", torch.zeros(self.batch_size, device=self.device))
            keys.append(f"drawn_{name}")
        if self.setpoint_step_share > 0:
            never = torch.full(
                self.batch_size, self.max_steps + 1, dtype=torch.int64, device=self.device
            )
            self.drawn_setpoint_step_at = never
            self.drawn_setpoint_after_step = torch.zeros(self.batch_size, device=self.device)
            keys += ["drawn_setpoint_step_at", "drawn_setpoint_after_step"]
        #: the tensors a checkpoint saves (level, measurement, history, drawn quantities).
        self.plant_state_keys = tuple(keys)

    @property
    def varies(self) -> bool:
        """True when some quantity is drawn per episode (a distribution of plants)."""
        return bool(self.ranges) or self.setpoint_step_share > 0

    @property
    def stochastic(self) -> bool:
        """True when noise or disturbance make the plant stochastic."""
        return self.measurement_noisy or self.disturbed

    @property
    def measurement_noisy(self) -> bool:
        """True when the measured level may differ from the true one."""
        noise = self.ranges.get("measurement_noise_std", (0.0, self.measurement_noise_std))
        return noise[1] > 0

    @property
    def disturbed(self) -> bool:
        """True when the actual inflow may differ from the commanded one."""
        noise = self.ranges.get("inflow_disturbance_std", (0.0, self.inflow_disturbance_std))
        return noise[1] > 0

    def plant_value(self, name: str) -> float | torch.Tensor:
        """The plants' ``area``, ``outlet_coefficient``, ``measurement_noise_std`` or
        ``inflow_disturbance_std``: the drawn tensor (shape ``batch``) or the fixed float."""
        if name in self.ranges:
            return getattr(self, f"drawn_{name}")
        return getattr(self, name)

    @property
    def n_observations(self) -> int:
        """Length of the ``observation`` vector."""
        extra = (3 if self.observer else 0) + (4 if self.oracle_observation else 0)
        return self._observer_start + extra

    @property
    def _observer_start(self) -> int:
        """Where the observer's entries (filtered error, estimated extra inflow, steady-state
        inflow; see :meth:`_observe`) start: after the 3 base entries and the history's 2 per step."""
        return 3 + 2 * self.history_length

    @property
    def steady_state_action_index(self) -> int | None:
        """The observer's steady-state inflow (m^3/s) in ``observation``; ``None`` without the
        observer (or with discrete actions, which have no inflow to add a feedback to)."""
        if not self.observer or self.action_mode != "continuous":
            return None
        return self._observer_start + 2

    @property
    def tracking_error_index(self) -> int | None:
        """The observer's filtered level - setpoint (m) in ``observation``; ``None`` without it."""
        if not self.observer:
            return None
        return self._observer_start

    def _make_specs(self) -> None:
        b = self.batch_size
        self.observation_spec = Composite(
            observation=Unbounded((*b, self.n_observations), device=self.device),
            state=Categorical(self.n_level_bins, shape=b, device=self.device),
            level=Bounded(0.0, self.level_max, (*b, 1), device=self.device),
            setpoint=Unbounded((*b, 1), device=self.device),
            step_count=Unbounded((*b, 1), dtype=torch.int64, device=self.device),
            shape=b,
            device=self.device,
        )
        if self.varies:
            for key in PLANT_KEYS:
                dtype = torch.int64 if key == "setpoint_step_at" else torch.float32
                self.observation_spec[key] = Unbounded((*b, 1), dtype=dtype, device=self.device)
        if self.action_mode == "continuous":
            self.action_spec = Bounded(0.0, self.max_inflow, (*b, 1), device=self.device)
        else:
            self.action_spec = Categorical(len(self.flow_rates_list), shape=b, device=self.device)
        self.reward_spec = Unbounded((*b, 1), device=self.device)

    def inflow_of(self, action: torch.Tensor) -> torch.Tensor:
        """Commanded inflow (m^3/s, shape ``batch``) of an ``action`` tensor of this env."""
        if self.action_mode == "continuous":
            return self._clip_action(action.reshape(self.batch_size), 0.0, self.max_inflow)
        index = self._check_discrete_action(action.reshape(self.batch_size), len(self.flow_rates))
        if self.check_actions and index.dtype == torch.int64 and index.numel() >= _GATHER_MIN_NUMEL:
            # Checked to lie in range: index_select is the same gather as flow_rates[index],
            # about 4x faster on CPU for many plants.
            return self.flow_rates.index_select(0, index.reshape(-1)).reshape(index.shape)
        return self.flow_rates[index]

    def level_bin(self, level: torch.Tensor) -> torch.Tensor:
        """The chapter's tabular bin of a level: ``int(clip(h, 0, 10) / 10 * (n - 1))``."""
        frac = level.clamp(0.0, self.level_max) / self.level_max
        # No upper clamp of the bin is needed: frac <= 1 exactly, so frac * (n - 1) <= n - 1.
        return (frac * (self.n_level_bins - 1)).long()

    def current_setpoint(self) -> torch.Tensor:
        """Setpoint in force for each plant now (m)."""
        if self.varies:
            return self._drawn_setpoint(self.step_count)
        if self._fixed_setpoint is not None:
            return torch.full(
                self.step_count.shape,
                self._fixed_setpoint,
                dtype=self.setpoint_schedule.dtype,
                device=self.device,
            )
        step = self.step_count.clamp(max=self.max_steps)
        # index_select is the same gather as schedule[step], about 4x faster on CPU.
        return self.setpoint_schedule.index_select(0, step.reshape(-1)).reshape(step.shape)

    def _drawn_setpoint(self, step: torch.Tensor) -> torch.Tensor:
        """The setpoint of each plant at ``step`` (shape ``batch``) when some quantity is drawn."""
        if "setpoint" in self.ranges:
            setpoint = self.drawn_setpoint
        else:
            index = step.clamp(max=self.max_steps).reshape(-1)
            setpoint = self.setpoint_schedule.index_select(0, index).reshape(step.shape)
        if self.setpoint_step_share > 0:
            stepped = step >= self.drawn_setpoint_step_at
            setpoint = torch.where(stepped, self.drawn_setpoint_after_step, setpoint)
        return setpoint

    def dynamics(self, level: torch.Tensor, inflow: torch.Tensor) -> torch.Tensor:
        """:func:`tank_dynamics` with this env's parameters (the drawn ones: shape ``batch``)."""
        return tank_dynamics(
            level,
            inflow,
            area=self.plant_value("area"),
            outlet_coefficient=self.plant_value("outlet_coefficient"),
            dt=self.dt,
            level_max=self.level_max,
        )

    def reward_of(
        self, new_level: torch.Tensor, inflow: torch.Tensor, setpoint: torch.Tensor | float
    ) -> torch.Tensor:
        """The chapter's reward: ``-(h' - setpoint)^2 - penalty * F_in^2``."""
        return -((new_level - setpoint) ** 2) - self.inflow_penalty * inflow**2

    def _measure(self, mask: torch.Tensor | None = None) -> None:
        measured = self.level
        if self.measurement_noisy:
            # A drawn std is a tensor: every plant draws, so the draws of step t are the same
            # whatever the policy did (common random numbers).
            std = self.plant_value("measurement_noise_std")
            measured = (self.level + self._normal(std)).clamp(0.0, self.level_max)
        if mask is None:
            self.measured_level = measured.clone()
        else:
            self.measured_level = torch.where(mask, measured, self.measured_level)

    def _placed(self, names: set[str]) -> None:
        # A level placed by hand is read without noise at first (the reset's first reading).
        if "level" in names and "measured_level" not in names:
            self.measured_level = self.level.clone()
        # ... and the observer starts from that reading, as at a reset.
        if self.observer and "level" in names and "observer_state" not in names:
            self.observer_state, self.observer_covariance = self.filter.initial(self.measured_level)

    def _draw(self, name: str, fresh: torch.Tensor, mask: torch.Tensor | None) -> None:
        old = getattr(self, name)
        setattr(self, name, fresh.to(old.dtype) if mask is None else torch.where(mask, fresh, old))

    def _draw_plants(self, mask: torch.Tensor | None) -> None:
        """Draw the per-episode quantities of the plants where ``mask`` is true (``None``: all)."""
        for name, (low, high) in self.ranges.items():
            self._draw(f"drawn_{name}", self._uniform(low, high), mask)
        if self.setpoint_step_share > 0:
            low, high = self.ranges["setpoint"]
            first, last = self.setpoint_step_window
            has_step = self._uniform(0.0, 1.0) < self.setpoint_step_share
            at = (first + self._uniform(0.0, 1.0) * (last - first + 1)).floor().clamp(max=last)
            at = torch.where(has_step, at, torch.full_like(at, self.max_steps + 1))
            self._draw("drawn_setpoint_step_at", at.long(), mask)
            self._draw("drawn_setpoint_after_step", self._uniform(low, high), mask)

    def _init_state(self, mask: torch.Tensor | None) -> None:
        if self.varies:
            self._draw_plants(mask)
        fresh = self._uniform(self.init_level_low, self.init_level_high)
        self.level = fresh if mask is None else torch.where(mask, fresh, self.level)
        self._measure(mask)
        if self.history_length:
            # No earlier measurement: the first one repeated; no earlier inflow: 0.
            repeated = self.measured_level.unsqueeze(-1).expand_as(self.measurement_history)
            zero = torch.zeros_like(self.inflow_history)
            if mask is None:
                self.measurement_history, self.inflow_history = repeated.clone(), zero
            else:
                rows = mask.unsqueeze(-1)
                self.measurement_history = torch.where(rows, repeated, self.measurement_history)
                self.inflow_history = torch.where(rows, zero, self.inflow_history)
        if self.observer:
            state, covariance = self.filter.initial(self.measured_level)
            if mask is not None:
                rows = mask.unsqueeze(-1)
                state = torch.where(rows, state, self.observer_state)
                covariance = torch.where(rows, covariance, self.observer_covariance)
            self.observer_state, self.observer_covariance = state, covariance

    def _remember(self, inflow: torch.Tensor) -> None:
        """Push the measurement before this step and the inflow commanded into the history."""
        self.measurement_history = torch.cat(
            [self.measured_level.unsqueeze(-1), self.measurement_history[..., :-1]], dim=-1
        )
        self.inflow_history = torch.cat(
            [inflow.unsqueeze(-1), self.inflow_history[..., :-1]], dim=-1
        )

    def _advance(self, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        inflow = self.inflow_of(action)
        actual = inflow
        if self.disturbed:
            std = self.plant_value("inflow_disturbance_std")
            actual = (inflow + self._normal(std)).clamp(min=0.0)
        # A fixed setpoint enters the reward as a number: the same float32 subtraction as with a
        # tensor full of it, without making and reading one.
        setpoint = self._fixed_setpoint
        if setpoint is None or self.varies:
            setpoint = self.current_setpoint()
        if self.history_length:
            self._remember(inflow)
        self.level = self.dynamics(self.level, actual)
        self._measure()
        if self.observer:
            # The filter sees what a controller sees: the new measurement and the inflow it
            # commanded (not the disturbed actual one).
            self.observer_state, self.observer_covariance = self.filter.update(
                self.measured_level, self.observer_state, self.observer_covariance, inflow
            )
        reward = self.reward_of(self.level, inflow, setpoint)
        return reward, torch.zeros_like(reward, dtype=torch.bool)

    def _observation(self, measured: torch.Tensor, setpoint: torch.Tensor) -> torch.Tensor:
        """``[measured, measured - setpoint, setpoint]`` along the last dimension."""
        if measured.numel() < _COLUMNS_MIN_NUMEL:
            return torch.stack([measured, measured - setpoint, setpoint], dim=-1)
        # For many plants: each column written in place (the error straight into its column),
        # instead of the slow strided concatenation of torch.stack (same numbers).
        observation = torch.empty((*measured.shape, 3), dtype=measured.dtype, device=self.device)
        observation[..., 0] = measured
        torch.sub(measured, setpoint, out=observation[..., 1])
        observation[..., 2] = setpoint
        return observation

    def _observe(self) -> dict[str, torch.Tensor]:
        setpoint = self.current_setpoint()
        measured = self.measured_level
        observation = self._observation(measured, setpoint)
        extra = []
        if self.history_length:
            # The changes since the earlier measurements, not the levels themselves: the same
            # information, but the small differences that reveal the plant are not buried in a
            # large common level (which a network's first layer would have to cancel exactly).
            change = measured.unsqueeze(-1) - self.measurement_history
            extra += [change, self.inflow_history]
        if self.observer:
            level, disturbance = self.observer_state.unbind(-1)
            steady = self.filter.steady_inflow(disturbance, setpoint)
            extra.append(torch.stack([level - setpoint, disturbance, steady], dim=-1))
        if self.oracle_observation:
            extra.append(
                torch.stack(
                    [self._as_batch(self.plant_value(name)) for name in HIDDEN_PARAMETERS], dim=-1
                )
            )
        if extra:
            observation = torch.cat([observation, *extra], dim=-1)
        out = {
            "observation": observation,
            "state": self.level_bin(measured),
            "level": self.level.unsqueeze(-1).clone(),
            "setpoint": setpoint.unsqueeze(-1),
            "step_count": self.step_count.unsqueeze(-1).clone(),
        }
        if self.varies:
            out.update({key: value.unsqueeze(-1) for key, value in self.plant_keys().items()})
        return out

    def _as_batch(self, value: float | torch.Tensor) -> torch.Tensor:
        if isinstance(value, torch.Tensor):
            return value.clone()
        return torch.full(self.batch_size, value, device=self.device)

    def plant_keys(self) -> dict[str, torch.Tensor]:
        """The oracle keys of the plants (shape ``batch``): which plant each one is this episode."""
        if self.setpoint_step_share > 0:
            step_at, after = self.drawn_setpoint_step_at, self.drawn_setpoint_after_step
        else:
            step_at = torch.full(
                self.batch_size, self.max_steps + 1, dtype=torch.int64, device=self.device
            )
            after = torch.zeros(self.batch_size, device=self.device)
        return {
            "outlet_coefficient": self._as_batch(self.plant_value("outlet_coefficient")),
            "area": self._as_batch(self.plant_value("area")),
            "inflow_disturbance_std": self._as_batch(self.plant_value("inflow_disturbance_std")),
            "setpoint_step_at": step_at.clone(),
            "setpoint_after_step": after.clone(),
        }

    def episode_metrics(self, trajectory, alive):
        """Tank metrics per episode: MSE/IAE/ISE of the level, overshoot, settling time, inflow TV.

        MSE averages ``(h - setpoint)^2`` over the levels *including the start*, as the chapter
        does (101 levels for 100 steps). IAE and ISE integrate ``|e|`` and ``e^2`` over time
        (``dt`` per step). Overshoot is the largest excursion past the setpoint on the far side of
        the start (m, 0 if none). Settling time is the first time (s) after which the level stays
        within 2% of the setpoint to the end of the episode (the horizon if never). Inflow total
        variation is ``sum |F_t - F_{t-1}|``.
        """
        level0 = trajectory["level"][..., :1, 0]
        levels = torch.cat([level0, trajectory["next", "level"][..., 0]], dim=-1)
        setpoints = torch.cat(
            [trajectory["setpoint"][..., :1, 0], trajectory["setpoint"][..., 0]], dim=-1
        )
        error = levels - setpoints
        dt = self.dt
        mse = (error**2).mean(-1)
        iae = error[..., 1:].abs().sum(-1) * dt
        ise = (error[..., 1:] ** 2).sum(-1) * dt
        start_sign = torch.sign(error[..., :1])
        overshoot = (-error * start_sign).clamp(min=0.0).amax(-1)
        band = 0.02 * setpoints.abs()
        outside = error.abs() > band
        # index of the last step outside the band, +1 => first step of the final settled stretch
        steps = torch.arange(levels.shape[-1], device=levels.device)
        last_outside = torch.where(outside, steps, torch.full_like(steps, -1)).amax(-1)
        settled = last_outside + 1
        settling_time = settled.to(levels.dtype) * dt
        inflow = self._inflow_history(trajectory)
        total_variation = (inflow[..., 1:] - inflow[..., :-1]).abs().sum(-1)
        return {
            "mse": mse,
            "iae": iae,
            "ise": ise,
            "overshoot": overshoot,
            "settling_time": settling_time,
            "inflow_total_variation": total_variation,
            "mean_inflow": inflow.mean(-1),
        }

    def _inflow_history(self, trajectory) -> torch.Tensor:
        action = trajectory["action"]
        if self.action_mode == "continuous":
            return action[..., 0].clamp(0.0, self.max_inflow)
        return self.flow_rates[action]


def steady_state_inflow(level: float, outlet_coefficient: float = 0.5) -> float:
    """Inflow (m^3/s) that holds the tank at ``level`` m: ``k * sqrt(h)``."""
    return outlet_coefficient * math.sqrt(level)
