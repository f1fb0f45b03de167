"""Model-predictive control of the tank on its nominal model, made offset-free, batched in torch.

What a control engineer would bring to a tank whose outlet, area and sensor are not quite known:

* **The model.** The nominal tank (outlet coefficient 0.5, area 1 m^2: the chapter's) plus an
  *integrating disturbance* ``d``, an unknown extra inflow (m^3/s) that absorbs whatever the model
  gets wrong::

      h' = h + (F + d - k0 sqrt(h)) / A0 * dt,      d' = d

* **The estimator.** An extended Kalman filter on ``(h, d)`` from the measured level
  (:class:`~rl4eng.plants.tank.estimator.LevelDisturbanceFilter`, which the env's ``observer``
  option shares), with the process noise ``q_level`` (m^2), ``q_disturbance`` ((m^3/s)^2) and the measurement noise
  ``r_measurement`` (m^2) per step. A wrong outlet coefficient or area shows as a steady ``d``,
  which the planner then compensates: no steady offset (*offset-free MPC*). Without the
  disturbance state (``offset_free=False``) the controller is the certainty-equivalent nominal
  MPC, which keeps the offset the model error makes.
* **The planner.** Every step, the inflow sequence over ``horizon`` steps maximising the env's own
  reward on the model, from the estimate, with the setpoint of now held over the horizon; the
  first inflow is applied, and the plan is made again at the next step. The planning problem has
  a one-dimensional state, so it is solved exactly by dynamic programming on a level grid, for
  every disturbance and setpoint of a grid at once, once per process (about a second): the
  ``horizon - 1``-step value ``W(h; d, s)``. Online, each plant evaluates the first inflow by a
  one-step lookahead ``max_F r(h', F) + W(h'; d, s)`` at its estimate (``W`` read by linear
  interpolation), over the inflow grid and a finer grid around the best: the same first move as
  re-solving the horizon problem from scratch (up to the grids), for thousands of plants in a few
  tensor operations.

The filter's covariances are tuned like the PID's gains: on *training* plants only
(:func:`tune_mpc`, a small grid search on noisy rollouts of the training distribution).
"""

from __future__ import annotations

import itertools
import json
import time
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase

from rl4eng.plants.tank.env import TankLevelEnv
from rl4eng.plants.tank.estimator import (
    NOMINAL_AREA,
    NOMINAL_OUTLET_COEFFICIENT,
    LevelDisturbanceFilter,
)
from rl4eng.plants.tank.physics import tank_dynamics
from rl4eng.plants.tank.tuning import TrainingDraws, training_draws
from rl4eng.policy import FixedPolicy

__all__ = ["MPCTuning", "TankMPC", "horizon_values", "mpc_returns", "tune_mpc", "tuned_mpc"]

#: the disturbance grid of the planner's table (m^3/s): wide enough for the area 0.7-2 m^2 and
#: outlet 0.35-0.65 of the conditions; an estimate outside is clipped to it.
DISTURBANCE_GRID = (-1.5, 1.5, 16)
#: nodes of the setpoint grid of the planner's table, on ``[0, level_max]``.
SETPOINT_NODES = 21


@dataclass(frozen=True)
class PlannerModel:
    """What the planner's table depends on (the cache key of :func:`horizon_values`)."""

    area: float
    outlet_coefficient: float
    dt: float
    level_max: float
    inflow_penalty: float
    inflows: tuple[float, ...]
    horizon: int
    n_levels: int
    #: ``(low, high, count)`` of the disturbance grid (m^3/s) and the setpoint grid (m).
    disturbance_grid: tuple[float, float, int]
    setpoint_grid: tuple[float, float, int]


_TABLES: dict[PlannerModel, tuple[torch.Tensor, ...]] = {}


def horizon_values(
    model: PlannerModel,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The planner's ``(horizon - 1)``-step value on the model, for a grid of ``(d, s)``.

    ``W[j, k, i]`` is the best return of ``horizon - 1`` steps from level node ``i`` with the
    disturbance ``d_j`` and setpoint ``s_k`` held constant (float64, cached per model).

    Returns:
        ``(W, levels, disturbances, setpoints)``: ``(D, S, L)`` and the three grids.
    """
    if model in _TABLES:
        return _TABLES[model]
    f64 = {"dtype": torch.float64}
    levels = torch.linspace(0.0, model.level_max, model.n_levels, **f64)
    disturbances = torch.linspace(*model.disturbance_grid, **f64)
    setpoints = torch.linspace(*model.setpoint_grid, **f64)
    inflows = torch.tensor(model.inflows, **f64)
    # (D, L, F): the model's next level; it does not depend on the setpoint.
    arrival = tank_dynamics(
        levels.reshape(1, -1, 1),
        (inflows.reshape(1, 1, -1) + disturbances.reshape(-1, 1, 1)).clamp(min=0.0),
        area=model.area,
        outlet_coefficient=model.outlet_coefficient,
        dt=model.dt,
        level_max=model.level_max,
    )
    step = model.level_max / (model.n_levels - 1)
    position = arrival / step
    lower = position.floor().clamp(0, model.n_levels - 2)
    weight = (position - lower).unsqueeze(1)  # (D, 1, L, F)
    n_d, n_s, n_l, n_f = disturbances.numel(), setpoints.numel(), model.n_levels, inflows.numel()
    index = lower.long().reshape(n_d, 1, n_l * n_f).expand(n_d, n_s, n_l * n_f)
    reward = -((arrival.unsqueeze(1) - setpoints.reshape(1, -1, 1, 1)) ** 2)
    reward = reward - model.inflow_penalty * inflows**2  # (D, S, L, F)
    value = torch.zeros(n_d, n_s, n_l, **f64)
    for _ in range(model.horizon - 1):
        slope = torch.zeros_like(value)
        slope[..., :-1] = value[..., 1:] - value[..., :-1]
        following = value.gather(-1, index).view(n_d, n_s, n_l, n_f)
        following = following + weight * slope.gather(-1, index).view(n_d, n_s, n_l, n_f)
        value = (reward + following).amax(-1)
    _TABLES[model] = (value, levels, disturbances, setpoints)
    return _TABLES[model]


def _bracket(x: torch.Tensor, low: float, high: float, count: int):
    """Lower node, upper node and weight of ``x`` on a uniform grid (``x`` clipped to it)."""
    step = (high - low) / (count - 1)
    position = ((x - low) / step).clamp(0.0, count - 1.0)
    lower = position.floor().clamp(max=count - 2)
    return lower.long(), lower.long() + 1, position - lower


class TankMPC(FixedPolicy):
    """Offset-free MPC of the tank: a Kalman filter on (level, disturbance) and a DP planner.

    Reads the measured level ``observation[..., 0]`` (m), the ``setpoint`` (m) and
    ``step_count``; writes ``"action"`` (continuous: inflow, ``(*batch, 1)`` m^3/s; discrete: the
    index of the flow rate) and its memory: the estimate ``mpc_state`` = ``[level (m),
    disturbance (m^3/s)]``, its covariance ``mpc_covariance`` = ``[P_hh, P_hd, P_dd]`` and the
    inflow it commanded, ``mpc_inflow``. At ``step_count == 0`` the memory is cleared. See the
    module docstring.

    Args:
        env: the tank whose actions, ``dt``, horizon limits and reward are used.
        model_area: the model's area (m^2), 1 by default (the nominal tank).
        model_outlet_coefficient: the model's outlet coefficient, 0.5 by default.
        horizon: steps of the plan (>= 1).
        offset_free: estimate the integrating disturbance (``False``: the certainty-equivalent
            nominal MPC, ``d = 0``).
        q_level: process noise of the level per step (m^2); this and the next two may be
            tensors of the flattened batch shape (one filter per plant, for the tuner).
        q_disturbance: process noise of the disturbance per step ((m^3/s)^2).
        r_measurement: measurement noise variance (m^2).
        initial_disturbance_var: the disturbance's variance at the start ((m^3/s)^2).
        n_levels: nodes of the planner's level grid (10 cm apart by default: the lookahead at the
            estimate, with a finer local inflow search, makes up for it).
        n_inflows: nodes of the continuous inflow grid (discrete mode: the env's rates).
        refine_points: inflows searched around the best grid inflow (continuous mode).
        disturbance_grid: ``(low, high, count)`` of the table's disturbances (m^3/s).
        setpoint_nodes: nodes of the table's setpoints on ``[0, level_max]``.
        memory_prefix: prefix of the memory keys.
    """

    def __init__(
        self,
        env: TankLevelEnv,
        *,
        model_area: float = NOMINAL_AREA,
        model_outlet_coefficient: float = NOMINAL_OUTLET_COEFFICIENT,
        horizon: int = 20,
        offset_free: bool = True,
        q_level: float | torch.Tensor = 1e-4,
        q_disturbance: float | torch.Tensor = 1e-3,
        r_measurement: float | torch.Tensor = 1e-2,
        initial_disturbance_var: float = 0.1,
        n_levels: int = 101,
        n_inflows: int = 21,
        refine_points: int = 21,
        disturbance_grid: tuple[float, float, int] = DISTURBANCE_GRID,
        setpoint_nodes: int = SETPOINT_NODES,
        memory_prefix: str = "mpc",
    ) -> None:
        if int(horizon) < 1:
            raise ValueError(f"horizon={horizon!r} is invalid: the plan needs >= 1 step")
        super().__init__(["observation", "setpoint", "step_count"])
        self.discrete = env.action_mode == "discrete"
        self.max_inflow = float(env.max_inflow)
        if self.discrete:
            inflows = tuple(float(f) for f in env.flow_rates_list)
        else:
            inflows = tuple(torch.linspace(0.0, self.max_inflow, int(n_inflows)).double().tolist())
        self.model = PlannerModel(
            area=float(model_area),
            outlet_coefficient=float(model_outlet_coefficient),
            dt=float(env.dt),
            level_max=float(env.level_max),
            inflow_penalty=float(env.inflow_penalty),
            inflows=inflows,
            horizon=int(horizon),
            n_levels=int(n_levels),
            disturbance_grid=tuple(disturbance_grid),
            setpoint_grid=(0.0, float(env.level_max), int(setpoint_nodes)),
        )
        self.offset_free = bool(offset_free)
        self.q_level, self.q_disturbance = q_level, q_disturbance
        self.r_measurement = r_measurement
        self.initial_disturbance_var = float(initial_disturbance_var)
        #: the estimator of (level, disturbance): the one copy the env's ``observer`` uses too.
        self.filter = LevelDisturbanceFilter(
            area=self.model.area,
            outlet_coefficient=self.model.outlet_coefficient,
            dt=self.model.dt,
            level_max=self.model.level_max,
            q_level=q_level,
            q_disturbance=q_disturbance,
            r_measurement=r_measurement,
            initial_disturbance_var=initial_disturbance_var,
            offset_free=offset_free,
        )
        self.refine_points = 0 if self.discrete else int(refine_points)
        self.inflow_step = self.max_inflow / (max(len(inflows), 2) - 1)
        started = time.perf_counter()
        table, _, _, _ = horizon_values(self.model)
        #: wall time of building (or fetching) the planner's table (s).
        self.solve_seconds = time.perf_counter() - started
        self.register_buffer("table", table)
        self.register_buffer("inflow_grid", torch.tensor(inflows, dtype=torch.float64))
        self.state_key = f"{memory_prefix}_state"
        self.covariance_key = f"{memory_prefix}_covariance"
        self.inflow_key = f"{memory_prefix}_inflow"
        self.memory_keys = [self.state_key, self.covariance_key, self.inflow_key]
        self.out_keys = ["action", *self.memory_keys]

    # ------------------------------------------------------------------ the estimator
    def _model_step(self, level: torch.Tensor, inflow: torch.Tensor, disturbance: torch.Tensor):
        return self.filter.model_step(level, inflow, disturbance)

    def estimate(
        self,
        measurement: torch.Tensor,
        start: torch.Tensor,
        state: torch.Tensor | None,
        covariance: torch.Tensor | None,
        inflow: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One Kalman step (:class:`LevelDisturbanceFilter`): predict from the last estimate and
        inflow, correct with ``measurement``.

        Args:
            measurement: measured level (m), ``(b,)`` float64.
            start: ``(b,)`` bool, true at an episode start (the estimate restarts there).
            state: the estimate remembered (``None``: nothing remembered).
            covariance: its covariance (``None``: nothing remembered).
            inflow: the inflow commanded last (``None``: nothing remembered).

        Returns:
            ``(state, covariance)``: ``(b, 2)`` and ``(b, 3)``.
        """
        fresh_state, fresh_cov = self.filter.initial(measurement)
        if state is None or covariance is None or inflow is None:
            return fresh_state, fresh_cov
        new_state, new_cov = self.filter.update(measurement, state, covariance, inflow)
        keep = start.unsqueeze(-1)
        return torch.where(keep, fresh_state, new_state), torch.where(keep, fresh_cov, new_cov)

    # ------------------------------------------------------------------ the planner
    def plan(self, level: torch.Tensor, disturbance: torch.Tensor, setpoint: torch.Tensor):
        """The first inflow of the horizon's plan (m^3/s) and its index in the inflow grid (b,)."""
        m = self.model
        # W(.; d, s) of each plant: bilinear in (d, s) on the table's grid, then linear in h'.
        dj, dj1, dw = _bracket(disturbance, *m.disturbance_grid)
        sk, sk1, sw = _bracket(setpoint, *m.setpoint_grid)
        table = self.table
        rows = (
            table[dj, sk] * ((1 - dw) * (1 - sw)).unsqueeze(-1)
            + table[dj1, sk] * (dw * (1 - sw)).unsqueeze(-1)
            + table[dj, sk1] * ((1 - dw) * sw).unsqueeze(-1)
            + table[dj1, sk1] * (dw * sw).unsqueeze(-1)
        )  # (b, L)

        def q(inflow: torch.Tensor) -> torch.Tensor:  # inflow (b, n) or (n,)
            arrival = self._model_step(level.unsqueeze(-1), inflow, disturbance.unsqueeze(-1))
            lo, hi, w = _bracket(arrival, 0.0, m.level_max, m.n_levels)
            following = rows.gather(-1, lo) * (1 - w) + rows.gather(-1, hi) * w
            penalty = m.inflow_penalty * inflow**2
            return -((arrival - setpoint.unsqueeze(-1)) ** 2) - penalty + following

        grid = self.inflow_grid
        values = q(grid)
        index = values.argmax(-1)
        inflow = grid[index]
        if self.refine_points > 1:
            offsets = torch.linspace(
                -self.inflow_step, self.inflow_step, self.refine_points, dtype=grid.dtype
            )
            local = (inflow.unsqueeze(-1) + offsets).clamp(0.0, self.max_inflow)
            best = q(local).argmax(-1, keepdim=True)
            inflow = local.gather(-1, best).squeeze(-1)
        return inflow, index

    # ------------------------------------------------------------------ the policy
    def _compute(self, tensordict: TensorDictBase):
        shape = tensordict.batch_size
        measurement = tensordict.get("observation")[..., 0].reshape(-1).double()
        setpoint = tensordict.get("setpoint").reshape(-1).double()
        step_count = tensordict.get("step_count", None)
        start = (
            torch.zeros_like(measurement, dtype=torch.bool)
            if step_count is None
            else step_count.reshape(-1) == 0
        )

        def memory(key: str, width: int | None) -> torch.Tensor | None:
            value = tensordict.get(key, None)
            if value is None:
                return None
            return value.reshape(-1, width).double() if width else value.reshape(-1).double()

        state, covariance = self.estimate(
            measurement,
            start,
            memory(self.state_key, 2),
            memory(self.covariance_key, 3),
            memory(self.inflow_key, None),
        )
        inflow, index = self.plan(state[:, 0], state[:, 1], setpoint)
        return shape, inflow, index, state, covariance

    def _action(self, shape, inflow: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        if self.discrete:
            return index.reshape(shape)
        return inflow.float().reshape(*shape, 1)

    def act(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The action of every plant (reads the memory, does not write it)."""
        shape, inflow, index, _, _ = self._compute(tensordict)
        return self._action(shape, inflow, index)

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write ``"action"`` and the updated memory into ``tensordict``."""
        shape, inflow, index, state, covariance = self._compute(tensordict)
        tensordict.set("action", self._action(shape, inflow, index))
        tensordict.set(self.state_key, state.reshape(*shape, 2))
        tensordict.set(self.covariance_key, covariance.reshape(*shape, 3))
        tensordict.set(self.inflow_key, inflow.reshape(*shape, 1))
        return tensordict

    def extra_repr(self) -> str:
        m = self.model

        def show(x) -> str:
            return f"{x:.3g}" if isinstance(x, float) else f"tensor{tuple(x.shape)}"

        return (
            f"model_area={m.area}, model_outlet_coefficient={m.outlet_coefficient}, "
            f"horizon={m.horizon}, offset_free={self.offset_free}, q_level={show(self.q_level)}, "
            f"q_disturbance={show(self.q_disturbance)}, r_measurement={show(self.r_measurement)}"
        )


# ---------------------------------------------------------------------------------------- tuning
#: the candidate covariances of :func:`tune_mpc` (each a log grid).
Q_LEVEL_GRID = (1e-4, 1e-3, 1e-2)
Q_DISTURBANCE_GRID = (1e-4, 1e-3, 1e-2, 1e-1)
R_MEASUREMENT_GRID = (1e-3, 1e-2, 3e-2)


def mpc_returns(
    env: TankLevelEnv,
    draws: TrainingDraws,
    candidates: list[dict[str, float]],
    *,
    offset_free: bool = True,
    **settings,
) -> torch.Tensor:
    """Episode returns of MPC filter settings on training plants, in one batched simulation.

    Args:
        env: the tank (its actions, ``dt``, horizon and reward).
        draws: the training plants (:func:`~rl4eng.plants.tank.tuning.training_draws`).
        candidates: ``q_level``, ``q_disturbance``, ``r_measurement`` of each candidate.
        offset_free: as in :class:`TankMPC`.
        **settings: further keyword arguments of :class:`TankMPC`.

    Returns:
        ``(C, S)`` returns (sums of the env's rewards).
    """
    n_cand, n_plants = len(candidates), draws.starts.numel()

    def per_candidate(key: str) -> torch.Tensor:
        values = torch.tensor([c[key] for c in candidates], dtype=torch.float64)
        return values.repeat_interleave(n_plants)

    policy = TankMPC(
        env,
        offset_free=offset_free,
        q_level=per_candidate("q_level"),
        q_disturbance=per_candidate("q_disturbance"),
        r_measurement=per_candidate("r_measurement"),
        **settings,
    )

    def tile(x: float | torch.Tensor) -> float | torch.Tensor:
        return x.repeat(n_cand) if isinstance(x, torch.Tensor) else x

    level = tile(draws.starts.float())
    area, outlet = tile(draws.area), tile(draws.outlet_coefficient)
    total = torch.zeros_like(level, dtype=torch.float64)
    state = covariance = inflow = None
    start = torch.ones_like(level, dtype=torch.bool)
    for t in range(env.max_steps):
        setpoint = draws.setpoint_at(t)
        setpoint = tile(setpoint.reshape(-1)) if setpoint.ndim else setpoint.expand_as(level)
        measured = level
        if draws.measurement_noise is not None:
            measured = (level + tile(draws.measurement_noise[t])).clamp(0.0, env.level_max)
        state, covariance = policy.estimate(measured.double(), start, state, covariance, inflow)
        inflow, _ = policy.plan(state[:, 0], state[:, 1], setpoint.double())
        command = inflow.float()
        actual = command
        if draws.disturbance is not None:
            actual = (command + tile(draws.disturbance[t])).clamp(min=0.0)
        level = tank_dynamics(
            level, actual, area=area, outlet_coefficient=outlet, dt=env.dt, level_max=env.level_max
        )
        total += env.reward_of(level, command, setpoint.float()).double()
        start = torch.zeros_like(start)
    return total.reshape(n_cand, n_plants)


@dataclass(frozen=True)
class MPCTuning:
    """Result of :func:`tune_mpc`: the filter's covariances and how they were found."""

    q_level: float
    q_disturbance: float
    r_measurement: float
    train_return: float
    n_candidates: int
    n_plants: int
    seed: int
    seconds: float


_TUNED: dict[str, MPCTuning] = {}


def tune_mpc(
    env: TankLevelEnv, *, seed: int = 12345, n_plants: int = 64, offset_free: bool = True
) -> MPCTuning:
    """The filter covariances maximising the mean return on ``n_plants`` training plants.

    A grid search over :data:`Q_LEVEL_GRID` x :data:`Q_DISTURBANCE_GRID` x
    :data:`R_MEASUREMENT_GRID` (without the disturbance state, ``q_disturbance`` is unused and
    not searched), on the plants (and noise) :func:`training_draws` gives for ``seed``;
    deterministic, cached per env parameters and seed.
    """
    key = json.dumps(
        [type(env).__name__, env.params, seed, n_plants, offset_free], sort_keys=True, default=list
    )
    if key in _TUNED:
        return _TUNED[key]
    began = time.perf_counter()
    draws = training_draws(env, n_plants, seed)
    disturbance_grid = Q_DISTURBANCE_GRID if offset_free else (0.0,)
    candidates = [
        {"q_level": q, "q_disturbance": d, "r_measurement": r}
        for q, d, r in itertools.product(Q_LEVEL_GRID, disturbance_grid, R_MEASUREMENT_GRID)
    ]
    returns = mpc_returns(env, draws, candidates, offset_free=offset_free).mean(-1)
    best = int(returns.argmax())
    _TUNED[key] = MPCTuning(
        **candidates[best],
        train_return=float(returns[best]),
        n_candidates=len(candidates),
        n_plants=n_plants,
        seed=int(seed),
        seconds=time.perf_counter() - began,
    )
    return _TUNED[key]


def tuned_mpc(
    env: TankLevelEnv,
    *,
    tune_seed: int = 12345,
    tuned_on: TankLevelEnv | None = None,
    offset_free: bool = True,
) -> TankMPC:
    """:class:`TankMPC` on the nominal model with its filter tuned on training plants.

    Args:
        env: the tank the controller runs on.
        tune_seed: seed of the training plants.
        tuned_on: tune on this tank (the training distribution) instead of ``env``.
        offset_free: as in :class:`TankMPC`.

    Returns:
        The controller, with its :class:`MPCTuning` as ``tuning``.
    """
    result = tune_mpc(
        env if tuned_on is None else tuned_on, seed=tune_seed, offset_free=offset_free
    )
    policy = TankMPC(
        env,
        offset_free=offset_free,
        q_level=result.q_level,
        q_disturbance=result.q_disturbance if offset_free else 0.0,
        r_measurement=result.r_measurement,
    )
    policy.tuning = result
    return policy
