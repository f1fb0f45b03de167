"""A plant declared from its physics: one class gives the env, the baselines, the optimum and more.

A user writes the plant's states with their bounds, its actuators with theirs, its parameters
(:class:`Param`), where episodes start, what is measured and what the setpoint is, and the
physics: ``derivatives`` (a batched ODE right-hand side) or ``step`` (discrete-time physics), and
the ``reward``::

    @register_plant
    class HeatedRoom(PhysicsPlant):
        \"\"\"A room with an electric heater: C dT/dt = P - (T - T_out) / R.\"\"\"

        name = "heated_room"
        states = {"temperature": (-10.0, 40.0)}
        actions = {"heater_power": (0.0, 2.0)}
        units = {"temperature": "°C", "heater_power": "kW"}
        measured = "temperature"
        starts = {"temperature": (10.0, 20.0)}
        dt, horizon = 60.0, 120
        capacity = Param(2.0, "heat capacity (kWh/K)", gt=0.0)
        resistance = Param(5.0, "thermal resistance to outside (K/kW)", gt=0.0)
        outdoor = Param(5.0, "outdoor temperature (°C)")
        setpoint = Param(21.0, "wanted temperature (°C)")

        def derivatives(self, state, action, p):
            heat_loss = (state["temperature"] - p.outdoor) / p.resistance
            return {"temperature": (action["heater_power"] - heat_loss) / p.capacity / 3600.0}

        def reward(self, state, action, next_state, p):
            error = next_state["temperature"] - p.setpoint
            return -(error**2) - 0.01 * action["heater_power"] ** 2

From that declaration come:

* the env (:class:`PhysicsEnv`, an :class:`~rl4eng.plants.env.EngineeringEnv`: batched, seeded,
  partial reset), generated per plant with one keyword argument per :class:`Param` (checked
  against its bounds with a one-line error) plus ``action_mode`` (``continuous`` or ``discrete``:
  ``action_levels`` evenly spaced values of each actuator, ``env.action_values``), ``state_bins``
  (the tabular state of Q-learning: the measured state binned) and ``horizon``. Those arguments
  are the ``env=<name>`` config group and its ``--help`` (the Param docs);
* :meth:`PhysicsPlant.step_model`, the control step the planners read
  (:class:`rl4eng.control.model.StepModel`): the same function the env steps with;
* the baselines ``pid`` (the declared ``pid_gains``, the reference; without them the tuned
  gains), ``pid_tuned`` (tuned on training draws), ``mpc`` and ``random``, and the optimum: dynamic
  programming over a grid of the declared states, its grid checked by refinement;
* a trajectory figure (every state and actuator against time, one line per policy), the tracking
  metrics of the tables, and a Gymnasium id (``rl4eng/<ClassName>-v0`` unless ``gym_id`` is set).

**Integration.** ``derivatives`` is integrated by the classical 4th-order Runge-Kutta scheme
(``integrator = "rk4"``, the default) or explicit Euler (``"euler"``) with ``substeps`` equal
steps per control step of ``dt`` seconds, the action held over the step (a zero-order hold).
Every stage's state is clipped to the declared bounds (a level cannot go below 0, where
``sqrt`` would fail), and so is the state after the step. Quantities are float32 in the env
(and so in the PID tuner's simulations) and in the CEM-planned MPC, float64 in the DP (the
optimum, the MPC of one or two states): write the physics with torch operations that accept both.

**The parameters** ``p`` that ``derivatives``, ``step`` and ``reward`` receive hold every
:class:`Param` by name (floats) plus ``p.setpoint`` (the setpoint in force, a float or, for a
time-varying setpoint, a tensor of the batch shape) and ``p.t`` (the control step index, an int64
tensor of the batch shape).
"""

from __future__ import annotations

import difflib
import inspect
import logging
import math
import numbers
import types
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, ClassVar, Literal

import numpy as np
import torch
from torchrl.data import Bounded, Categorical, Composite, Unbounded

from rl4eng.errors import PlantError
from rl4eng.plants.env import EngineeringEnv
from rl4eng.plants.params import FROM_SIGNATURE, Param
from rl4eng.plants.plant import Metric, Plant

log = logging.getLogger(__name__)

if TYPE_CHECKING:
    from rl4eng.control.model import StepModel
    from rl4eng.policy import FixedPolicy

__all__ = ["Param", "Params", "PhysicsEnv", "PhysicsPlant"]

Tensors = dict[str, torch.Tensor]

#: env arguments every physics plant has besides its Params (a Param may not take these names).
_ENV_ARGS = ("action_mode", "action_levels", "state_bins", "horizon")
_RUNTIME_ARGS = ("batch_size", "device", "seed", "check_actions", "params")
_INTEGRATORS = ("rk4", "euler")
#: declaration classes whose physics was checked (:meth:`PhysicsPlant.check_physics`).
_PHYSICS_CHECKED: set[type] = set()


class Params(types.SimpleNamespace):
    """The parameters the physics reads: every :class:`Param` by name, ``setpoint`` and ``t``."""

    def replace(self, **changes: Any) -> Params:
        """A copy with ``changes``."""
        return Params(**{**vars(self), **changes})

    def __getattr__(self, name: str) -> Any:
        # Only for a name that is not set: a misspelt parameter in the physics is named with
        # what there is (a plain AttributeError, so that hasattr and copy behave as before).
        if name.startswith("__"):
            raise AttributeError(name)
        known = sorted(vars(self))
        close = difflib.get_close_matches(name, known, n=1)
        hint = f"did you mean p.{close[0]}? " if close else ""
        raise AttributeError(
            f"p.{name} is not a parameter of this plant: {hint}it has {', '.join(known)} "
            "(declare a Param for a new one)"
        )


# ---------------------------------------------------------------------------------- the env
class PhysicsEnv(EngineeringEnv):
    """The batched env of a :class:`PhysicsPlant` (one subclass is generated per plant).

    Keys: each declared state under its name (true value, shape ``(*batch, 1)``, its spec
    ``Bounded`` by the declared bounds), ``setpoint`` (``(*batch, 1)``), ``observation`` = [the
    states in declared order, setpoint, measured - setpoint, step_count / horizon] (``Bounded``
    by bounds derived from the declaration, so agents can normalise from them), ``state`` (the
    measured state binned into ``state_bins`` bins) and ``step_count``. Actions: continuous, the
    actuators' values ``(*batch, n_actions)`` clipped to their bounds; discrete, an index into
    :attr:`action_values`.

    Args:
        action_mode: ``"continuous"`` actuator values, or ``"discrete"`` indices into
            ``action_levels`` evenly spaced values of each actuator (all their combinations).
        action_levels: values per actuator in the discrete mode (>= 2).
        state_bins: bins of the measured state in the tabular ``state`` (>= 2).
        horizon: control steps per episode (> 0).
        **params: the plant's :class:`Param` values, then ``batch_size``, ``device``, ``seed``,
            ``check_actions`` (see :class:`~rl4eng.plants.env.EngineeringEnv`).
    """

    #: the declaration this env class was generated from.
    plant: ClassVar[PhysicsPlant]

    def __init__(self, **kwargs: Any) -> None:
        plant = self.plant
        runtime = {k: kwargs.pop(k) for k in _RUNTIME_ARGS if k in kwargs}
        runtime.pop("params", None)
        unknown = sorted(set(kwargs) - set(plant.param_table) - set(_ENV_ARGS))
        if unknown:
            known = ", ".join([*plant.param_table, *_ENV_ARGS])
            raise TypeError(
                f"{unknown[0]} is not a parameter of the {plant.name} plant: choose from {known}"
            )
        values = {
            name: param.check(name, kwargs.get(name, param.default))
            for name, param in plant.param_table.items()
        }
        self.action_mode = kwargs.get("action_mode", "continuous")
        if self.action_mode not in ("continuous", "discrete"):
            raise ValueError(
                f"action_mode={self.action_mode!r} is invalid: choose 'continuous' or 'discrete'"
            )
        self.action_levels = _check_int("action_levels", kwargs.get("action_levels", 5), 2)
        self.state_bins = _check_int("state_bins", kwargs.get("state_bins", 20), 2)
        self.max_steps = _check_int("horizon", kwargs.get("horizon", plant.horizon), 1)
        self.horizon = self.max_steps
        #: seconds per control step (the PID's control period).
        self.dt = float(plant.dt)
        #: the plant's parameters as the physics reads them (``p``); see :class:`Params`.
        self.p = Params(**values)
        plant.check_params(self.p)
        plant.check_physics(self.p)
        self.state_names = tuple(plant.states)
        self.action_names = tuple(plant.actions)
        self.plant_state_keys = self.state_names
        self.state_low = torch.tensor([b[0] for b in plant.states.values()])
        self.state_high = torch.tensor([b[1] for b in plant.states.values()])
        self.action_low = torch.tensor([b[0] for b in plant.actions.values()])
        self.action_high = torch.tensor([b[1] for b in plant.actions.values()])
        params = {
            **values,
            "action_mode": self.action_mode,
            "action_levels": self.action_levels,
            "state_bins": self.state_bins,
            "horizon": self.max_steps,
        }
        super().__init__(params=params, **runtime)
        for bounds in ("state_low", "state_high", "action_low", "action_high"):
            setattr(self, bounds, getattr(self, bounds).to(self.device))
        #: the discrete mode's actions: ``(K, n_actions)`` physical values (every combination of
        #: ``action_levels`` evenly spaced values per actuator, the first actuator slowest).
        self.action_values = plant.action_grid(self.action_levels).to(self.device)
        for name in self.state_names:
            setattr(self, name, torch.zeros(self.batch_size, device=self.device))

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        b, device, plant = self.batch_size, self.device, self.plant
        low, high = self.observation_bounds()
        specs: dict[str, Any] = {
            name: Bounded(lo, hi, (*b, 1), device=device) for name, (lo, hi) in plant.states.items()
        }
        specs["setpoint"] = Unbounded((*b, 1), device=device)
        specs["observation"] = Bounded(
            torch.as_tensor(low).expand(*b, len(low)).clone(),
            torch.as_tensor(high).expand(*b, len(high)).clone(),
            (*b, len(low)),
            device=device,
        )
        specs["state"] = Categorical(self.state_bins, shape=b, device=device)
        specs["step_count"] = Unbounded((*b, 1), dtype=torch.int64, device=device)
        self.observation_spec = Composite(**specs, shape=b, device=device)
        if self.action_mode == "continuous":
            n = len(plant.actions)
            self.action_spec = Bounded(
                self.action_low.expand(*b, n).clone(),
                self.action_high.expand(*b, n).clone(),
                (*b, n),
                device=device,
            )
        else:
            n = self.action_levels ** len(plant.actions)
            self.action_spec = Categorical(n, shape=b, device=device)
        self.reward_spec = Unbounded((*b, 1), device=device)

    def observation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of ``observation``: the states', the measured state's (setpoint), its width
        either way (the error), and [0, 1] (the time)."""
        plant = self.plant
        lo, hi = plant.states[plant.measured]
        low = [b[0] for b in plant.states.values()] + [lo, lo - hi, 0.0]
        high = [b[1] for b in plant.states.values()] + [hi, hi - lo, 1.0]
        low += [b[0] for b in plant.features.values()]  # then the declared features'
        high += [b[1] for b in plant.features.values()]
        return np.array(low, np.float32), np.array(high, np.float32)

    # ------------------------------------------------------------------ dynamics
    def state_dict_of(self) -> Tensors:
        """The plants' states by name (shape ``batch``)."""
        return {name: getattr(self, name) for name in self.state_names}

    def actuators_of(self, action: torch.Tensor) -> torch.Tensor:
        """The actuators' physical values ``(*batch, n_actions)`` of an ``action`` of this env."""
        if self.action_mode == "continuous":
            action = action.reshape(*self.batch_size, len(self.action_names))
            return self._clip_action(action, self.action_low, self.action_high)
        index = self._check_discrete_action(
            action.reshape(self.batch_size), len(self.action_values)
        )
        return self.action_values[index]

    def _init_state(self, mask: torch.Tensor | None) -> None:
        fresh = self.plant.draw_starts(self.batch_size, self.rng, self.p, device=self.device)
        for name in self.state_names:
            value = fresh[name].to(self.device, torch.float32).clamp(*self.plant.states[name])
            setattr(
                self, name, value if mask is None else torch.where(mask, value, getattr(self, name))
            )

    def _advance(self, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        values = self.actuators_of(action)
        actuators = dict(zip(self.action_names, values.unbind(-1), strict=True))
        before = self.state_dict_of()
        new, reward = self.plant.transition(before, actuators, self.step_count, self.p)
        if self.check_actions:
            self._check_finite_step(before, actuators, new, reward)
        for name in self.state_names:
            setattr(self, name, new[name])
        return reward, torch.zeros(self.batch_size, dtype=torch.bool, device=self.device)

    def _check_finite_step(self, before, actuators, new, reward) -> None:
        """Refuse a step whose next state or reward is NaN or infinite, naming the plant's method,
        the step and the first plant's state and action (a state is clipped to its bounds, so
        only NaN gets through; one ``amax`` pass each, as for the actions)."""
        bad = [n for n in self.state_names if bool(torch.isnan(new[n].amax()))]
        what = self.plant.physics_method()
        if not bad and not bool(torch.isfinite(reward.abs().amax())):
            bad, what = ["reward"], "reward"
        if not bad:
            return
        value = new[bad[0]] if bad[0] != "reward" else reward
        row = int((~torch.isfinite(value)).reshape(-1).nonzero()[0])
        at = ", ".join(
            f"{n}={float(v.reshape(-1)[row]):.6g}" for n, v in (*before.items(), *actuators.items())
        )
        step = int(self.step_count.reshape(-1)[row])
        raise PlantError(
            f"{type(self.plant).__name__}.{what}() gave a non-finite {bad[0]} at step {step} from "
            f"{at}: the physics must stay finite for every state in its bounds and every action "
            "in its range"
        )

    def current_setpoint(self) -> torch.Tensor:
        """The setpoint in force for each plant now (shape ``batch``)."""
        setpoint = self.plant.setpoint_at(self.step_count, self.p)
        return torch.as_tensor(setpoint, dtype=torch.float32, device=self.device).expand(
            self.batch_size
        )

    def tabular_state(self, measured: torch.Tensor) -> torch.Tensor:
        """The bin of the measured state: ``floor((y - low) / (high - low) * bins)``, clipped."""
        low, high = self.plant.states[self.plant.measured]
        frac = (measured - low) / (high - low)
        return (frac * self.state_bins).long().clamp(0, self.state_bins - 1)

    def _observe(self) -> Tensors:
        states = self.state_dict_of()
        setpoint = self.current_setpoint()
        measured = states[self.plant.measured]
        time = self.step_count.to(torch.float32) / self.max_steps
        observation = torch.stack(
            [*states.values(), setpoint, measured - setpoint, time.clamp(max=1.0)], dim=-1
        )
        if self.plant.features:
            features = self.plant.features_at(states, self.step_count, self.p)
            observation = torch.cat([observation, features.to(observation)], dim=-1)
        out = {name: value.unsqueeze(-1).clone() for name, value in states.items()}
        out.update(
            observation=observation,
            state=self.tabular_state(measured),
            setpoint=setpoint.unsqueeze(-1).clone(),
            step_count=self.step_count.unsqueeze(-1).clone(),
        )
        return out

    @property
    def tracking_error_index(self) -> int | None:
        """Where ``observation`` holds measured - setpoint."""
        return len(self.state_names) + 1

    # ------------------------------------------------------------------ evaluation support
    def episode_metrics(self, trajectory, alive):
        """Tracking metrics per episode: MSE and IAE of measured - setpoint, mean of each actuator.

        MSE averages the squared error over the states *including the start* (``horizon + 1``
        values, as the tank does); IAE integrates ``|error|`` over the steps (``dt`` each); an
        actuator's mean is over the steps inside the episode.
        """
        key = self.plant.measured
        values = torch.cat([trajectory[key][..., :1, 0], trajectory["next", key][..., 0]], dim=-1)
        setpoints = torch.cat(
            [trajectory["setpoint"][..., :1, 0], trajectory["next", "setpoint"][..., 0]], dim=-1
        )
        error = (values - setpoints).double()
        mask = alive.double()
        out = {
            "mse": (error[..., :1] ** 2 + (error[..., 1:] ** 2 * mask).sum(-1, keepdim=True))[
                ..., 0
            ]
            / (1 + mask.sum(-1)),
            "iae": (error[..., 1:].abs() * mask).sum(-1) * self.plant.dt,
        }
        action = trajectory["action"]
        if self.action_mode == "continuous":
            values = action.clamp(self.action_low, self.action_high)
        else:
            values = self.action_values[action]
        for i, name in enumerate(self.action_names):
            out[f"mean_{name}"] = (values[..., i].double() * mask).sum(-1) / mask.sum(-1).clamp(
                min=1
            )
        return out


def _check_int(name: str, value: Any, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{name}={value!r} is invalid: it must be a whole number >= {low}")
    return int(value)


# ---------------------------------------------------------------------------------- the plant
class PhysicsPlant(Plant):
    """A plant declared from its physics (see the module docstring for a whole example).

    Class attributes to set:
        name: the registry name (``env=<name>``).
        states: state name -> ``(low, high)`` bounds, in the state's unit: the state is clipped
            to them, and they are the optimum's grid.
        actions: actuator name -> ``(low, high)``, the bounds the actuator saturates at.
        units: state or actuator name -> unit (tables and figures).
        measured: the state the PID reads and the tracking metrics are of.
        starts: state name -> ``(low, high)``: where episodes start, uniformly (or override
            :meth:`start`).
        dt: seconds per control step.
        horizon: control steps per episode.
        setpoint: a :class:`Param` (or a number), or a method ``setpoint(self, t, p)`` of the
            step index ``t`` (int64 tensor) for a time-varying one; it must lie in the
            measured state's bounds.
        integrator, substeps: how ``derivatives`` is integrated (``"rk4"`` or ``"euler"``;
            steps per control step).
        pid_gains: ``(kp, ki, kd)`` of the ``pid`` baseline, the reference (score 0): the
            engineer's own gains (``None``: the tuned gains, ``pid`` is then ``pid_tuned``).
        pid_actuator: the actuator the PIDs drive, on a plant of several (``None``: the only
            one); the others are held at ``pid_hold``.
        pid_hold: actuator name -> the value it is held at while the PIDs drive
            ``pid_actuator`` (an actuator left out: its low bound).
        dp_points: grid points per state dimension of the optimum (the refinement check halves
            the grid step once to see whether it is fine enough).
        dp_action_points: actuator values the optimum's backward pass searches per actuator
            (``None``: :func:`rl4eng.control.dp.solve`'s default); the policy re-searches finely
            around the best one at run time.
        mpc_horizon: the ``mpc`` baseline's planning window in steps (``None``: a quarter of the
            episode); it plans by the optimum's DP on the same grid over that window, reading
            the true state, with no terminal cost (a window as long as the episode is the
            optimum itself).
        mpc_points: the MPC's grid (``None``: ``dp_points``); a coarser one makes a plant that
            varies in time (one window solved per step) cheaper.
        time_varying: the physics or the reward reads ``p.t`` (a setpoint method makes the plant
            time-varying by itself); the planners then solve each step's window apart. A plant
            that reads ``p.t`` without it is refused (:meth:`check_physics`).
        features: name -> ``(low, high)`` of what a controller sees besides the states, the
            setpoint, the error and the time through the episode (the hour of the day in an
            episode of several days, the price in force, a forecast): their values come from
            :meth:`feature_values`, and the agents read them at the end of ``observation``,
            standardised from these bounds. The baselines and the optimum read the model and
            ``t`` already.
        gym_id: the Gymnasium id (default ``rl4eng/<ClassName>-v0``).
        any :class:`Param`: a physical parameter (an env argument).

    Methods to write: ``reward(state, action, next_state, p)`` and either
    ``derivatives(state, action, p)`` (dict of ``d state / dt`` per second) or
    ``step(state, action, p)`` (dict of the next state). ``state`` and ``action`` are dicts of
    tensors of one batch shape, by name. With ``features``: ``feature_values(state, p)``.
    """

    states: ClassVar[Mapping[str, tuple[float, float]]] = {}
    actions: ClassVar[Mapping[str, tuple[float, float]]] = {}
    units: ClassVar[Mapping[str, str]] = {}
    measured: ClassVar[str] = ""
    starts: ClassVar[Mapping[str, tuple[float, float]]] = {}
    dt: ClassVar[float] = 1.0
    horizon: ClassVar[int] = 100
    integrator: ClassVar[Literal["rk4", "euler"]] = "rk4"
    substeps: ClassVar[int] = 4
    pid_gains: ClassVar[tuple[float, float, float] | None] = None
    pid_actuator: ClassVar[str | None] = None
    pid_hold: ClassVar[Mapping[str, float]] = {}
    dp_points: ClassVar[int | tuple[int, ...]] = 101
    dp_action_points: ClassVar[int | None] = None
    mpc_horizon: ClassVar[int | None] = None
    mpc_points: ClassVar[int | tuple[int, ...] | None] = None
    time_varying: ClassVar[bool] = False
    features: ClassVar[Mapping[str, tuple[float, float]]] = {}
    reference = "pid"
    reference_text = "PID (`pid`)"
    tuned_baselines = ("pid_tuned",)
    command_budget_s = 60.0
    finite_horizon = True  # scored on the return over ``horizon`` steps, as the optimum is
    keep_best = True  # the best validated policy, not the last (``algo.keep_best``)

    #: name -> Param of the declaration (filled when the class is created).
    param_table: ClassVar[dict[str, Param]] = {}

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        cls.param_table = {
            name: value
            for klass in reversed(cls.__mro__)
            for name, value in vars(klass).items()
            if isinstance(value, Param)
        }
        if "name" in vars(cls) and cls.name:
            cls._check_declaration()
            cls.env_cls = _make_env_class(cls)
            # The env steps with an instance of the declaration (its physics and reward).
            cls.env_cls.plant = cls()
            if "gym_id" not in vars(cls):
                cls.gym_id = f"rl4eng/{cls.__name__}-v0"
            if "title" not in vars(cls):
                cls.title = cls.name.replace("_", " ")
            cls.metrics = cls.metrics or cls._default_metrics()

    # ------------------------------------------------------------------ declaration checks
    @classmethod
    def _check_declaration(cls) -> None:
        """Refuse a declaration that cannot work, naming what to fix (at class creation)."""
        where = f"plant {cls.__name__}"

        def fail(problem: str) -> None:
            raise TypeError(f"{where}: {problem}")

        for pname in cls.param_table:
            if pname in _ENV_ARGS or pname in _RUNTIME_ARGS or pname == "t":
                fail(f"Param {pname!r} takes a name the env uses: rename it")
            if cls.param_table[pname].default is FROM_SIGNATURE:
                fail(f"Param {pname!r} has no default: give Param(default, doc)")
        if not cls.states:
            fail("declare `states = {name: (low, high)}`")
        if not cls.actions:
            fail("declare `actions = {name: (low, high)}`")
        reserved = set(dir(PhysicsEnv)) | {"observation", "state", "setpoint", "action", "reward"}
        tables = (("state", cls.states), ("action", cls.actions), ("feature", cls.features))
        for kind, table in tables:
            for key, bounds in table.items():
                if not str(key).isidentifier() or key in reserved:
                    fail(f"{kind} name {key!r} is not allowed (a Python name not used by the env)")
                if len(bounds) != 2 or not float(bounds[0]) < float(bounds[1]):
                    fail(f"{kind} {key!r} has bounds {bounds!r}: give (low, high) with low < high")
        if set(cls.states) & set(cls.actions):
            fail("a state and an action share a name")
        shared = sorted(set(cls.features) & (set(cls.states) | set(cls.actions)))
        if shared:
            fail(f"features {shared} share a name with a state or an action: rename them")
        has_features = cls.feature_values is not PhysicsPlant.feature_values
        if bool(cls.features) != has_features:
            fail(
                "declare `features = {name: (low, high)}` and write `feature_values(state, p)` "
                "together (one is missing)"
            )
        if cls.measured not in cls.states:
            fail(f"measured={cls.measured!r} is not a state: choose one of {list(cls.states)}")
        if cls.pid_actuator is None and len(cls.actions) > 1:
            fail(
                f"the PIDs drive one actuator of {list(cls.actions)}: name it, "
                f"pid_actuator = {next(iter(cls.actions))!r} (the others are held at pid_hold, "
                "by default their low bound)"
            )
        if cls.pid_actuator is not None and cls.pid_actuator not in cls.actions:
            fail(
                f"pid_actuator={cls.pid_actuator!r} is not an action: choose one of {list(cls.actions)}"
            )
        for key, value in cls.pid_hold.items():
            if key not in cls.actions or key == cls.pid_actuator:
                fail(f"pid_hold names {key!r}: give values of the actuators the PIDs do not drive")
            low, high = cls.actions[key]
            if not low <= float(value) <= high:
                fail(f"pid_hold[{key!r}]={value} must lie within its bounds ({low}, {high})")
        own_start = cls.start is not PhysicsPlant.start
        if not own_start:
            missing = [s for s in cls.states if s not in cls.starts]
            if missing:
                fail(f"`starts` has no range for {missing}: give each state (low, high)")
            for key, (lo, hi) in cls.starts.items():
                s_lo, s_hi = cls.states[key]
                if not s_lo <= lo <= hi <= s_hi:
                    fail(
                        f"starts[{key!r}]=({lo}, {hi}) must lie within its bounds ({s_lo}, {s_hi})"
                    )
        has_ode = cls.derivatives is not PhysicsPlant.derivatives
        has_step = cls.step is not PhysicsPlant.step
        if has_ode == has_step:
            fail("write exactly one of `derivatives(state, action, p)` or `step(state, action, p)`")
        if cls.reward is PhysicsPlant.reward:
            fail("write `reward(state, action, next_state, p)`")
        if cls.integrator not in _INTEGRATORS:
            fail(f"integrator={cls.integrator!r}: choose one of {_INTEGRATORS}")
        if int(cls.substeps) < 1 or float(cls.dt) <= 0 or int(cls.horizon) < 1:
            fail("dt, substeps and horizon must be positive")
        setpoint = vars(cls).get("setpoint", getattr(cls, "setpoint", None))
        if setpoint is None:
            fail("declare `setpoint` (a Param, a number or a method setpoint(self, t, p))")
        gains = cls.pid_gains
        if gains is not None and not (
            isinstance(gains, (tuple, list))
            and len(gains) == 3
            and all(isinstance(g, (int, float)) and math.isfinite(g) for g in gains)
        ):
            fail(
                f"pid_gains={gains!r}: give (kp, ki, kd), three numbers (0 for a term you do not "
                "use), or leave pid_gains out for the tuned PID"
            )
        unknown = sorted(set(cls.units) - set(cls.states) - set(cls.actions))
        if unknown:
            fail(f"units names {unknown}: give units of the states and actions only")
        for attr in ("dp_points", "mpc_points", "dp_action_points"):
            value = getattr(cls, attr)
            points = value if isinstance(value, (tuple, list)) else (value,)
            if value is None and attr != "dp_points":
                continue
            per_state = isinstance(value, (tuple, list)) and attr != "dp_action_points"
            if per_state and len(value) != len(cls.states):
                fail(f"{attr}={value!r}: give one number of points per state ({len(cls.states)})")
            if not all(isinstance(n, numbers.Integral) and n >= 2 for n in points):
                fail(f"{attr}={value!r}: give whole numbers of grid points >= 2")

    @classmethod
    def _default_metrics(cls) -> tuple[Metric, ...]:
        unit = cls.units.get(cls.measured, "")
        # A compound unit is one factor: (rad/s)², not rad/s² (an acceleration).
        factor = unit if unit.replace("°", "").isalnum() else f"({unit})"
        metrics = [
            Metric("mse", f"MSE ({factor}²)" if unit else "MSE", "{:.4f}", report=True),
            Metric("iae", f"IAE ({factor}·s)" if unit else "IAE (s)", "{:.1f}"),
        ]
        for name in cls.actions:
            u = cls.units.get(name, "")
            metrics.append(
                Metric(f"mean_{name}", f"mean {name}" + (f" ({u})" if u else ""), "{:.3f}")
            )
        return tuple(metrics)

    # ------------------------------------------------------------------ what the author writes
    def derivatives(self, state: Tensors, action: Tensors, p: Params) -> Tensors:
        """``d state / dt`` (per second) of every state, by name (continuous-time physics)."""
        raise NotImplementedError

    def step(self, state: Tensors, action: Tensors, p: Params) -> Tensors:
        """The state after one control step of ``dt`` seconds (discrete-time physics)."""
        raise NotImplementedError

    def reward(
        self, state: Tensors, action: Tensors, next_state: Tensors, p: Params
    ) -> torch.Tensor:
        """The reward of one control step (shape: the batch's)."""
        raise NotImplementedError

    def feature_values(self, state: Tensors, p: Params) -> Tensors:
        """The value of each of ``features`` by name (shape: the batch's, or a number), seen
        with ``state`` before the step at ``p.t``; ``p.setpoint`` is the setpoint then."""
        raise NotImplementedError

    def start(self, shape: torch.Size, generator: torch.Generator, p: Params) -> Tensors:
        """Initial states by name (each of ``shape``), drawn with ``generator`` only.

        The default draws each state uniformly in its ``starts`` range, in declared order.
        """
        out = {}
        for name in self.states:
            low, high = self.starts[name]
            u = torch.rand(shape, generator=generator, device=generator.device)
            out[name] = low + (high - low) * u
        return out

    def check_physics(self, p: Params) -> None:
        """Refuse physics or a reward that the planners and a batch would silently get wrong
        (once per declaration class, when its first env is made).

        * It reads ``p.t`` but the plant is not declared ``time_varying``: the planners solve a
          time-invariant plant's step once for every step to go, so its optimum and MPC would
          take every step for its first (a tariff read off ``p.t`` silently ignored).
        * It mixes the plants of a batch (a mean, a sum, a ``float()`` over the batch): plant 0
          of two gets another rate or reward than plant 0 alone, and every result would depend
          on how many plants run side by side.

        Two starts, two actions (a quarter and three quarters of each actuator's range), ``p.t``
        watched; then the first alone.
        """
        cls = type(self)
        if cls in _PHYSICS_CHECKED:
            return
        _PHYSICS_CHECKED.add(cls)
        days = float(self.dt) * int(self.horizon) / 86400  # the declared episode
        if self.is_time_varying and not self.features and days >= 2:
            log.warning(
                "%s varies in time over an episode of %.3g days, and its agents see the time "
                "through the episode, not the time of day: if its physics or reward follows the "
                "day, declare features = {'hour': (0.0, 24.0)} and feature_values(state, p) "
                "(docs/guide/your-plant.md)",
                self.name,
                days,
            )
        read: list[str] = []

        class Watched(Params):
            def __getattribute__(self, name: str) -> Any:
                if name == "t":
                    read.append(name)
                return super().__getattribute__(name)

        generator = torch.Generator().manual_seed(0)
        starts = self.draw_starts(torch.Size([2]), generator, p)
        state = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in starts.items()}
        action = {
            n: torch.tensor([lo + (hi - lo) / 4, hi - (hi - lo) / 4], dtype=torch.float32)
            for n, (lo, hi) in self.actions.items()
        }
        method = self.physics_method()

        def call(rows: int, params: type[Params]) -> tuple[str, dict[str, torch.Tensor] | None]:
            x = {k: v[:rows] for k, v in state.items()}
            u = {k: v[:rows] for k, v in action.items()}
            t = torch.zeros(rows, dtype=torch.int64)
            q = params(**{**vars(p), "setpoint": self.setpoint_at(t, p), "t": t})
            out = getattr(self, method)(x, u, q)
            if not all(k in out for k in self.states):  # the first step names what is missing
                return method, None
            seen = "reward" if not read else method
            following = out if method == "step" else x
            out = {**out, "reward": self.reward(x, u, following, q)}
            try:
                values = {k: torch.as_tensor(v).expand(rows) for k, v in out.items()}
            except RuntimeError:  # a wrong shape: the first step names it (transition)
                values = None
            return seen, values

        seen, both = call(2, Watched)
        if read and not self.is_time_varying:
            raise PlantError(
                f"{cls.__name__}.{seen}() reads p.t, but the plant is not declared "
                "time_varying: its optimum and MPC would solve every step as the first; add "
                "time_varying = True to the class"
            )
        _, alone = call(1, Params)
        for key in [*self.states, "reward"] if both and alone else []:
            a, b = both[key][0].double(), alone[key][0].double()
            if bool(torch.isfinite(a) & torch.isfinite(b)) and bool(
                (a - b).abs() > 1e-4 * torch.maximum(a.abs(), b.abs()) + 1e-30
            ):
                who = "reward" if key == "reward" else method
                what = "reward" if key == "reward" else f"{key} rate" if method != "step" else key
                raise PlantError(
                    f"{cls.__name__}.{who}() gives a plant another {what} beside a second plant "
                    f"than alone ({float(a):.6g} against {float(b):.6g}): it mixes the plants of "
                    "a batch (a mean, sum, max or float() over them?); compute each plant's "
                    "value from its own state and action"
                )

    def features_at(self, state: Tensors, t: torch.Tensor, p: Params) -> torch.Tensor:
        """The ``features`` of the plants in ``state`` before step ``t``: ``(*t.shape, n)``, in
        declared order (:meth:`feature_values`, its output checked)."""
        name = f"{type(self).__name__}.feature_values()"
        values = self.feature_values(state, p.replace(setpoint=self.setpoint_at(t, p), t=t))
        missing = [n for n in self.features if n not in (values or {})]
        if missing:
            raise PlantError(f"{name} gave no {missing}: return a value for each of `features`")
        try:
            out = torch.stack(
                [
                    torch.as_tensor(values[n], dtype=torch.float32, device=t.device).expand(t.shape)
                    for n in self.features
                ],
                dim=-1,
            )
        except RuntimeError:
            shapes = {n: tuple(torch.as_tensor(values[n]).shape) for n in self.features}
            raise PlantError(
                f"{name} returned shapes {shapes} for a batch of {tuple(t.shape)}: return one "
                "value per plant, shaped as the states it reads (or a number)"
            ) from None
        if not bool(torch.isfinite(out).all()):
            raise PlantError(f"{name} gave a non-finite value: the features must stay finite")
        return out

    def check_params(self, p: Params) -> None:
        """Checks of parameters together (each alone is checked by its Param); raise ValueError.

        The default checks that a fixed setpoint lies within the measured state's bounds.
        """
        setpoint = self.setpoint_at(torch.zeros(1, dtype=torch.int64), p)
        low, high = self.states[self.measured]
        value = torch.as_tensor(setpoint, dtype=torch.float64)
        if bool((value < low).any() or (value > high).any()):
            raise ValueError(
                f"setpoint={value.flatten()[0].item():g} is out of range: it must lie in the "
                f"{self.measured} bounds [{low:g}, {high:g}]"
            )

    def pid_options(self) -> dict[str, Any]:
        """The PIDs' ``actuator`` and ``hold`` (:class:`rl4eng.control.pid.PID`) on a plant of
        several actuators; none on a plant of one."""
        if len(self.actions) == 1:
            return {}
        names = list(self.actions)
        hold = [float(self.pid_hold.get(n, self.actions[n][0])) for n in names]
        return {"actuator": names.index(self.pid_actuator), "hold": hold}

    # ------------------------------------------------------------------ the one copy of the physics
    def setpoint_at(self, t: torch.Tensor, p: Params) -> float | torch.Tensor:
        """The setpoint at step ``t`` (a float, or a tensor of ``t``'s shape)."""
        declared = type(self).setpoint
        if isinstance(declared, Param):
            return p.setpoint
        if callable(declared):
            return declared(self, t, p)
        return float(declared)

    def draw_starts(
        self, shape: torch.Size, generator: torch.Generator, p: Params, *, device: Any = "cpu"
    ) -> Tensors:
        """:meth:`start`, checked: every state, each of ``shape``."""
        fresh = self.start(shape, generator, p)
        name = type(self).__name__
        missing = [s for s in self.states if s not in fresh]
        if missing:
            raise PlantError(f"{name}.start() returned no value for {missing}")
        out = {}
        for key, (low, high) in self.states.items():
            value = torch.as_tensor(fresh[key], device=device)
            try:
                out[key] = value.expand(shape)
            except RuntimeError:
                raise PlantError(
                    f"{name}.start() gave {key} of shape {tuple(value.shape)} for a batch of "
                    f"shape {tuple(shape)}: return one tensor of the `shape` it is given per state"
                ) from None
            slack = 1e-6 * (high - low)  # rounding of a draw to the edge (then clipped)
            inside = (value.amin() >= low - slack) & (value.amax() <= high + slack)  # NaN: False
            if value.numel() and not bool(inside):
                bad = value[~((value >= low - slack) & (value <= high + slack))].reshape(-1)[0]
                raise PlantError(
                    f"{name}.start() gave {key}={float(bad):.6g} outside its bounds "
                    f"({low:g}, {high:g}): draw the starts within the declared states' bounds"
                )
        return out

    def clip(self, state: Tensors) -> Tensors:
        """Every state clipped to its declared bounds."""
        return {name: state[name].clamp(*self.states[name]) for name in self.states}

    def transition(
        self, state: Tensors, action: Tensors, t: torch.Tensor, p: Params
    ) -> tuple[Tensors, torch.Tensor]:
        """One control step: ``(next_state, reward)``; the env and the planners both call this.

        ``action`` must already lie in its bounds; ``t`` is the step index (int64, batch shape).
        """
        p = p.replace(setpoint=self.setpoint_at(t, p), t=t)
        if self.physics_method() == "step":
            new = self.clip(self._checked(self.step(state, action, p), state, action, "step"))
        else:
            new = self._integrate(state, action, p)
        reward = self.reward(state, action, new, p)
        try:
            reward = torch.as_tensor(reward).expand(t.shape)
        except RuntimeError:
            raise PlantError(self._shape_error(state, action, new, reward, t)) from None
        return new, reward.to(new[self.measured].dtype)

    @classmethod
    def physics_method(cls) -> str:
        """The method the declaration writes its physics in: ``"step"`` (discrete in time) or
        ``"derivatives"``."""
        return "step" if cls.step is not PhysicsPlant.step else "derivatives"

    def _shape_error(self, state, action, new, reward, t) -> str:
        """The one line for a step whose reward has the wrong shape."""
        given = [tuple(v.shape) for v in (*state.values(), *action.values()) if torch.is_tensor(v)]
        want = tuple(torch.broadcast_shapes(*given, tuple(t.shape)))
        return (
            f"{type(self).__name__}.reward() returned shape "
            f"{tuple(torch.as_tensor(reward).shape)} for states of shape {want}: return one value "
            "per plant, shaped as the states it reads (or a number)"
        )

    def _checked(self, values: Tensors, state: Tensors, action: Tensors, method: str) -> Tensors:
        """``values`` (the rates of ``derivatives`` or the next state of ``step``), refused where
        a state is missing or has more dimensions than the states and actions it was computed
        from (an extra ``unsqueeze`` or ``keepdim``: added to the state it would broadcast into
        a square and grow at every stage)."""
        missing = [s for s in self.states if s not in values]
        if missing:
            what = "rate" if method == "derivatives" else "next value"
            raise PlantError(
                f"{type(self).__name__}.{method}() has no {what} for {missing} (it returned "
                f"{sorted(values)}): return a dict with one {what} per state, by the states' names"
            )
        rank = max(v.dim() for v in (*state.values(), *action.values()) if torch.is_tensor(v))
        for key in self.states:
            value = values[key]
            if torch.is_tensor(value) and value.dim() > rank:
                shapes = {tuple(v.shape) for v in state.values() if torch.is_tensor(v)}
                raise PlantError(
                    f"{type(self).__name__}.{method}() gave {key} of shape "
                    f"{tuple(value.shape)} for states of shape {', '.join(map(str, shapes))}: "
                    "return one value per plant (no extra unsqueeze or keepdim), shaped as the "
                    "states it reads"
                )
        return values

    def _integrate(self, state: Tensors, action: Tensors, p: Params) -> Tensors:
        h = float(self.dt) / int(self.substeps)

        def f(x: Tensors) -> Tensors:
            return self.derivatives(x, action, p)

        def add(x: Tensors, k: Tensors, scale: float) -> Tensors:
            return self.clip({s: x[s] + scale * k[s] for s in self.states})

        x = state
        for substep in range(int(self.substeps)):
            # The rates' names and shapes are checked on the first stage, from the step's own
            # state and action (every later stage has the same: a wrong shape grows from there).
            k1 = f(x) if substep else self._checked(f(x), x, action, "derivatives")
            if self.integrator == "euler":
                x = add(x, k1, h)
                continue
            k2 = f(add(x, k1, h / 2))
            k3 = f(add(x, k2, h / 2))
            k4 = f(add(x, k3, h))
            slope = {s: (k1[s] + 2 * k2[s] + 2 * k3[s] + k4[s]) / 6 for s in self.states}
            x = add(x, slope, h)
        return x

    # ------------------------------------------------------------------ actions
    def action_grid(self, levels: int) -> torch.Tensor:
        """``(levels ** n_actions, n_actions)``: every combination of ``levels`` evenly spaced
        values of each actuator in its bounds (the first actuator varies slowest)."""
        axes = [torch.linspace(lo, hi, levels) for lo, hi in self.actions.values()]
        grids = torch.meshgrid(*axes, indexing="ij")
        return torch.stack([g.reshape(-1) for g in grids], dim=-1)

    # ------------------------------------------------------------------ for the planners
    def step_model(self, env: PhysicsEnv) -> StepModel:
        """The control step of ``env``'s plant as the planners read it (batched, any dtype)."""
        from rl4eng.control.model import StepModel

        names, p = self.state_names, env.p

        def step(state: torch.Tensor, action: torch.Tensor, t: torch.Tensor):
            # Each state a contiguous row: the physics' elementwise ops then run on dense memory.
            # The next state is returned as the transpose of its rows (same values, the layout
            # the next call reads without a copy).
            x = dict(zip(names, state.T.contiguous().unbind(0), strict=True))
            low = env.action_low.to(action.device, action.dtype)
            high = env.action_high.to(action.device, action.dtype)
            u = dict(zip(self.action_names, action.clamp(low, high).T.contiguous(), strict=True))
            new, reward = self.transition(x, u, t, p)
            return torch.stack([new[n] for n in names], dim=0).T, reward

        return StepModel(
            state_names=names,
            state_low=env.state_low.double().cpu(),
            state_high=env.state_high.double().cpu(),
            action_low=env.action_low.double().cpu(),
            action_high=env.action_high.double().cpu(),
            horizon=env.max_steps,
            step=step,
            action_values=env.action_values.double().cpu() if env.discrete_actions else None,
            time_invariant=not self.is_time_varying,
        )

    @property
    def is_time_varying(self) -> bool:
        """True when the step depends on ``t``: a setpoint method, or ``time_varying``."""
        return self.time_varying or not isinstance(type(self).setpoint, (Param, int, float))

    @property
    def state_names(self) -> tuple[str, ...]:
        """The states in declared order."""
        return tuple(self.states)

    @property
    def action_names(self) -> tuple[str, ...]:
        """The actuators in declared order."""
        return tuple(self.actions)

    # ------------------------------------------------------------------ Plant hooks
    def baselines(self, env, *, tune_seed, tuned_on=None):
        """``pid``, ``pid_tuned``, ``mpc`` and ``random`` (seed 0), from the declaration."""
        from rl4eng.plants.physics_baselines import physics_baselines

        return physics_baselines(self, env, tune_seed=tune_seed, tuned_on=tuned_on)

    def calibration_policy(self, env) -> FixedPolicy:
        """The ``pid`` (declared gains; without them, those the refinement check tunes)."""
        from rl4eng.plants.physics_baselines import reference_pid

        return reference_pid(self, env)

    def optimum(self, env) -> FixedPolicy:
        """Dynamic programming over the declared states' grid (see :meth:`refinement`)."""
        from rl4eng.plants.physics_baselines import physics_optimum

        return physics_optimum(self, env)

    def has_optimum(self, env) -> bool:
        """True for 1-2 states (the DP's grid); more: no optimum, scores use the best baseline."""
        return len(self.states) <= 2

    def refinement(self, env):
        """The optimum's refinement check (``exact``, ``points``, ``label``) on ``env``'s plant."""
        from rl4eng.plants.physics_baselines import physics_refinement

        return physics_refinement(self, env)

    def optimum_is_exact(self, env) -> bool:
        return self.has_optimum(env) and bool(self.refinement(env).exact)

    def optimum_label(self, env) -> str:
        if not self.has_optimum(env):
            from rl4eng.plants.physics_baselines import best_baseline

            return f"optimal (none: the best baseline, {best_baseline(self, env)})"
        refinement = self.refinement(env)
        return "optimal" if refinement.exact else f"optimal ({refinement.label})"

    def optimum_note(self, env) -> str | None:
        if not self.has_optimum(env):
            return (
                f"**No optimum**: the {self.title} has {len(self.states)} states, too many for the "
                "dynamic programme's grid; `optimal` (score 1) is the best baseline on training "
                "draws, not an optimum."
            )
        refinement = self.refinement(env)
        if refinement.exact:
            return None
        return f"**`optimal` is not exact**: {refinement.label} (its grid refinement changed it)."

    def plot_trajectories(self, env, trajectories, alive, out_dir, *, policies):
        from rl4eng.plants.physics_baselines import plot_physics_trajectories

        return [
            plot_physics_trajectories(self, env, trajectories, alive, out_dir / "trajectories.png")
        ]

    def observation_bounds(self, env):
        return env.observation_bounds()


def _make_env_class(plant_cls: type[PhysicsPlant]) -> type[PhysicsEnv]:
    """The env class of a declaration: a ``PhysicsEnv`` whose signature lists its parameters.

    The config schema (``env=<name>``) and ``--help`` read the constructor's signature and its
    docstring's ``Args:``; both are generated here from the Param table.
    """
    table = plant_cls.param_table
    keyword = inspect.Parameter.KEYWORD_ONLY
    parameters = [inspect.Parameter("self", inspect.Parameter.POSITIONAL_OR_KEYWORD)]
    annotations: dict[str, Any] = {}
    for name, param in table.items():
        parameters.append(inspect.Parameter(name, keyword, default=param.default))
        annotations[name] = param.type
    extra = {
        "action_mode": (Literal["continuous", "discrete"], "continuous"),
        "action_levels": (int, 5),
        "state_bins": (int, 20),
        "horizon": (int, int(plant_cls.horizon)),
    }
    for name, (kind, default) in extra.items():
        parameters.append(inspect.Parameter(name, keyword, default=default))
        annotations[name] = kind
    parameters.append(inspect.Parameter("kwargs", inspect.Parameter.VAR_KEYWORD))

    def __init__(self, **kwargs: Any) -> None:
        PhysicsEnv.__init__(self, **kwargs)

    __init__.__signature__ = inspect.Signature(parameters)
    __init__.__annotations__ = annotations
    summary = (inspect.getdoc(plant_cls) or plant_cls.name).splitlines()[0]
    args = [f"    {name}: {param.help()}" for name, param in table.items()]
    args += [
        "    action_mode: 'continuous' actuator values, or 'discrete' indices into "
        "action_levels evenly spaced values per actuator",
        "    action_levels: values per actuator in the discrete mode (>= 2)",
        "    state_bins: bins of the measured state in the tabular state (>= 2)",
        "    horizon: control steps per episode (> 0)",
    ]
    doc = (
        f"{summary}\n\nThe env of the {plant_cls.name} plant (a PhysicsEnv).\n\nArgs:\n"
        + "\n".join(args)
    )
    namespace = {
        "__init__": __init__,
        "__doc__": doc,
        "__module__": plant_cls.__module__,
        "__qualname__": f"{plant_cls.__qualname__}Env",
        "name": plant_cls.name,
        "plant": None,
    }
    return type(f"{plant_cls.__name__}Env", (PhysicsEnv,), namespace)
