"""The optimum of the tank: finite-horizon dynamic programming on a fine level grid.

The deterministic tank has a continuous state (the level h, m), a horizon of ``env.max_steps``
steps and a setpoint schedule ``env.setpoint_schedule``. With ``V_T = 0`` (no terminal cost) and,
backwards for ``t = T - 1, ..., 0``::

    Q_t(h, F) = reward_of(h', F, setpoint_t) + V_{t+1}(h'),     h' = dynamics(h, F)
    V_t(h)    = max_F Q_t(h, F)

the reward of the transition ``t -> t + 1`` is the env's own (:meth:`TankLevelEnv.reward_of`: the
level *after* the step against the setpoint in force at ``t``, and the penalty on the *commanded*
inflow) and ``h'`` is :meth:`TankLevelEnv.dynamics`, the single copy of the physics.

``V_t`` is tabulated on a uniform level grid over ``[0, level_max]`` and read between nodes by
linear interpolation; the inflow ``F`` ranges over the env's ``flow_rates`` (discrete mode) or a
uniform grid on ``[0, max_inflow]`` (continuous mode). Default grids, solved in float64 on one
CPU core:

* continuous: 2001 levels (5 mm apart) x 201 inflows (0.01 m^3/s apart), about 0.15 s;
* discrete: 8001 levels (1.25 mm apart) x the 5 flow rates, about 0.02 s.

Doubling both grids changes the optimal mean return from the default starts by under 0.01 %.

The policy does not interpolate a policy table: at each step it evaluates ``Q_t(h, F)`` at the
plant's *true* level for every inflow of the grid (and, in continuous mode, on a finer local grid
around the best one), using the env's dynamics and the interpolated ``V_{t+1}``, and takes the
best.

**Inflow disturbance** (the actual inflow is ``max(F + w, 0)`` with ``w ~ N(0, sigma^2)``): the
stochastic DP ``Q_t(h, F) = E_w[reward + V_{t+1}(h')]`` with the expectation by Gauss-Hermite
quadrature (``quadrature_nodes`` points), the optimum over the level grid of the plant that reads
its true level. **Measurement noise**: the plant is a partially observed one and no exact optimum
is computed here; with ``oracle=True`` this is the DP of the same plant reading the *true* level,
an oracle bound, not a controller of the measurement.

**Drawn plants** (a tank whose quantities are drawn per episode, ``env.varies``): the DP of each
plant, solved when the policy first meets it (from the oracle keys the env writes: outlet
coefficient, area, disturbance std, setpoint step), batched over the plants, on coarser default
grids: 201 levels and 21 inflows (the lookahead at the true level and its local refinement make
up for them: on fixed plants such grids move the realised optimal return by < 3e-5 relative) and
one quadrature node (the disturbance's expectation is not modelled: on the disturbed tank of the
condition grid the stochastic DP and this one differ by < 1e-5 relative). 200 plants solve in
about 0.7 s on one core.
"""

from __future__ import annotations

import time

import numpy as np
import torch
from tensordict import TensorDictBase

from rl4eng.plants.tank.env import PLANT_KEYS, TankLevelEnv, tank_dynamics
from rl4eng.policy import FixedPolicy

__all__ = ["TankOptimal"]

#: at most this many (plant, inflow) pairs are evaluated at once (bounds the memory of act()).
_CHUNK_ELEMENTS = 1 << 21
#: at most this many (plant, level, inflow, node) transitions are tabulated at once in a solve.
_SOLVE_CHUNK_ELEMENTS = 1 << 23


def normal_quadrature(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Nodes and weights of ``E[f(z)]``, ``z ~ N(0, 1)``, by ``n``-point Gauss-Hermite quadrature.

    Exact for polynomials of degree ``<= 2n - 1``; ``n = 1`` is ``f(0)``.
    """
    x, w = np.polynomial.hermite.hermgauss(int(n))
    return np.sqrt(2.0) * x, w / np.sqrt(np.pi)


def solve_plants(
    levels: torch.Tensor,
    inflows: torch.Tensor,
    schedule: torch.Tensor,
    *,
    area: torch.Tensor,
    outlet_coefficient: torch.Tensor,
    disturbance_std: torch.Tensor,
    dt: float,
    level_max: float,
    inflow_penalty: float,
    quadrature_nodes: int,
) -> torch.Tensor:
    """Backward induction for ``P`` tanks at once: ``V[p, t, i]`` at level node ``i``.

    Args:
        levels: the level grid (m), shape ``(L,)``, uniform on ``[0, level_max]``, float64.
        inflows: the commanded inflows searched (m^3/s), shape ``(F,)``.
        schedule: each plant's setpoint at each step (m), shape ``(P, T + 1)``.
        area: each plant's tank area (m^2), shape ``(P,)``.
        outlet_coefficient: each plant's outlet coefficient (m^2.5/s), shape ``(P,)``.
        disturbance_std: each plant's inflow disturbance std (m^3/s), shape ``(P,)``.
        dt: the env's step (s).
        level_max: the env's rim (m).
        inflow_penalty: the env's weight of the squared inflow in the reward.
        quadrature_nodes: Gauss-Hermite nodes of the expectation over the disturbance (plants
            with ``disturbance_std == 0`` are deterministic whatever it is).

    Returns:
        float64 ``(P, T + 1, L)``, ``V[:, T] = 0``.
    """
    n_plants, n_levels, n_inflows = schedule.shape[0], levels.numel(), inflows.numel()
    horizon = schedule.shape[1] - 1
    disturbed = bool(disturbance_std.gt(0).any())
    nodes, weights = normal_quadrature(quadrature_nodes if disturbed else 1)
    f64 = {"dtype": torch.float64, "device": levels.device}
    nodes, weights = torch.tensor(nodes, **f64), torch.tensor(weights, **f64)
    n_nodes = nodes.numel()
    value = torch.zeros(n_plants, horizon + 1, n_levels, **f64)
    rows = max(1, _SOLVE_CHUNK_ELEMENTS // (n_levels * n_inflows * n_nodes))
    penalty = inflow_penalty * inflows**2
    for first in range(0, n_plants, rows):
        part = slice(first, min(first + rows, n_plants))
        count = part.stop - part.start

        def column(x: torch.Tensor, part: slice = part, count: int = count) -> torch.Tensor:
            return x[part].to(torch.float64).reshape(count, 1, 1, 1)

        value[part] = _solve_part(
            value[part],
            schedule[part],
            levels,
            inflows,
            nodes,
            weights,
            penalty,
            area=column(area),
            outlet_coefficient=column(outlet_coefficient),
            disturbance_std=column(disturbance_std),
            dt=dt,
            level_max=level_max,
        )
    return value


def _solve_part(
    v: torch.Tensor,
    schedule: torch.Tensor,
    levels: torch.Tensor,
    inflows: torch.Tensor,
    nodes: torch.Tensor,
    weights: torch.Tensor,
    penalty: torch.Tensor,
    *,
    area: torch.Tensor,
    outlet_coefficient: torch.Tensor,
    disturbance_std: torch.Tensor,
    dt: float,
    level_max: float,
) -> torch.Tensor:
    """:func:`solve_plants` for one chunk of ``count`` plants: ``v`` (``(count, T + 1, L)``,
    zeros) filled backwards; the plants' parameters as ``(count, 1, 1, 1)`` columns."""
    count, n_levels = v.shape[0], levels.numel()
    n_inflows, n_nodes = inflows.numel(), nodes.numel()
    horizon = schedule.shape[1] - 1
    step = level_max / (n_levels - 1)
    f64 = {"dtype": torch.float64, "device": levels.device}
    # (plants, levels, inflows, nodes): the level after one step at each disturbance node.
    actual = (inflows.reshape(1, 1, -1, 1) + disturbance_std * nodes).clamp(min=0.0)
    arrival = tank_dynamics(
        levels.reshape(1, -1, 1, 1),
        actual,
        area=area,
        outlet_coefficient=outlet_coefficient,
        dt=dt,
        level_max=level_max,
    )
    position = arrival / step
    lower = position.floor().clamp(0, n_levels - 2)
    base = (torch.arange(count, device=levels.device) * n_levels).reshape(count, 1, 1, 1)
    index = (lower.long() + base).reshape(-1)
    shape = (count, n_levels, n_inflows, n_nodes)
    # E V(h') = sum_k w_k (V[lo_k] + frac_k (V[lo_k + 1] - V[lo_k])): the quadrature weight
    # folded into both terms once, so that each step is two gathers and two fused ops.
    frac = (position - lower) * weights
    node_weight = weights.expand(shape).contiguous() if n_nodes > 1 else None
    # E[h'] and E[h'^2]: the expected reward at setpoint s is -(E h'^2 - 2 s E h' + s^2).
    mean = (arrival * weights).sum(-1)
    square = (arrival**2 * weights).sum(-1)
    square += penalty
    slope = torch.zeros(count * n_levels, **f64)
    for t in range(horizon - 1, -1, -1):
        following = v[:, t + 1].reshape(-1)
        torch.sub(following[1:], following[:-1], out=slope[:-1])
        expected = following.index_select(0, index).view(shape)
        if node_weight is not None:
            expected.mul_(node_weight)
        expected.addcmul_(frac, slope.index_select(0, index).view(shape))
        q = expected.sum(-1) if n_nodes > 1 else expected.view(shape[:-1])
        setpoint = schedule[:, t].to(torch.float64).reshape(count, 1, 1)
        q.sub_(square)
        q.addcmul_(mean, 2 * setpoint)
        q.sub_(setpoint**2)
        v[:, t] = q.amax(dim=-1)
    return v


class TankOptimal(FixedPolicy):
    """Optimal tank controller: one-step lookahead on a dynamic-programming value table.

    Reads the true ``level`` (m), the ``setpoint`` (m) and ``step_count``, i.e. it is an oracle
    on the plant state, not a controller of the (possibly noisy) ``observation``. Writes the
    commanded inflow (continuous mode: float ``(*batch, 1)`` in m^3/s) or the index into
    ``env.flow_rates`` (discrete mode: int64 ``(*batch,)``). Ties go to the lowest inflow. Past the
    horizon (``step_count >= max_steps``) it maximises the one-step reward.

    The value is approximate only through the level grid and the inflow grid; the tests bound both
    (refinement changes the mean optimum by < 0.1 %, and the realised return of the policy matches
    :meth:`optimal_return`).

    Args:
        env: a :class:`~rl4eng.plants.tank.env.TankLevelEnv` of any batch size: deterministic,
            with inflow disturbance, with drawn quantities, or (``oracle=True``) noisy.
        n_levels: nodes of the level grid on ``[0, level_max]`` (>= 2). Default: 2001 in
            continuous mode (5 mm apart); 8001 in discrete mode (1.25 mm apart), where the value
            function has more kinks (the five rates cannot hold a level exactly) and five actions
            make the finer grid cheap; for drawn plants 201 and 2001.
        n_inflows: nodes of the inflow grid on ``[0, max_inflow]`` in continuous mode (>= 2;
            ignored in discrete mode, which uses the env's ``flow_rates``); default 201 (21 for
            drawn plants).
        refine_points: in continuous mode, the policy re-searches this many inflows spaced a
            tenth of the grid step around the best grid inflow (0 or 1: no refinement).
        quadrature_nodes: Gauss-Hermite nodes of the expectation over an inflow disturbance
            (default 7; 1 for drawn plants).
        oracle: accept a tank with measurement noise, and read its true level (an oracle bound:
            see the module docstring).

    Raises:
        ValueError: if ``env`` is not a tank, has measurement noise without ``oracle=True``, or a
            grid size is below 2.
    """

    def __init__(
        self,
        env: TankLevelEnv,
        *,
        n_levels: int | None = None,
        n_inflows: int | None = None,
        refine_points: int = 21,
        quadrature_nodes: int | None = None,
        oracle: bool = False,
    ) -> None:
        n_levels, n_inflows, quadrature_nodes = _grid_sizes(
            env, n_levels, n_inflows, quadrature_nodes, oracle=oracle
        )
        per_plant = env.varies
        continuous = env.action_mode == "continuous"
        in_keys = ["level", "setpoint", "step_count"]
        if per_plant:
            in_keys += list(PLANT_KEYS)
        super().__init__(in_keys=in_keys)
        #: True: solved for each plant it meets (the env draws its quantities per episode).
        self.per_plant = per_plant
        #: reads the true level of a plant whose measurement is noisy (an oracle bound).
        self.oracle = bool(env.measurement_noisy)
        self.continuous = continuous
        self.max_steps = int(env.max_steps)
        self.level_max = float(env.level_max)
        self.n_levels = int(n_levels)
        #: distance between level nodes (m).
        self.level_step = self.level_max / (self.n_levels - 1)
        self.refine_points = int(refine_points) if self.continuous else 0
        self.quadrature_nodes = int(quadrature_nodes)
        self.action_dtype = env.action_spec.dtype
        self.dt = float(env.dt)
        self.inflow_penalty = float(env.inflow_penalty)
        # Bound methods, not the env: an EnvBase is an nn.Module and must not become a submodule.
        self._dynamics = env.dynamics
        self._reward_of = env.reward_of
        #: the fixed plant's parameters (a drawn plant's come from the tensordict).
        self.area = float(env.area)
        self.outlet_coefficient = float(env.outlet_coefficient)
        self.disturbance_std = 0.0 if per_plant else float(env.inflow_disturbance_std)
        self.setpoint_drawn = "setpoint" in env.ranges
        f64 = {"dtype": torch.float64, "device": env.device}
        if self.continuous:
            inflows = torch.linspace(0.0, float(env.max_inflow), int(n_inflows), **f64)
            self.max_inflow = float(env.max_inflow)
            #: distance between inflow nodes (m^3/s), the refinement's search radius.
            self.inflow_step = self.max_inflow / (int(n_inflows) - 1)
        else:
            inflows = env.flow_rates.to(torch.float64)
        self.register_buffer("inflow_grid", inflows)
        self.register_buffer("setpoint_schedule", env.setpoint_schedule.to(torch.float64))
        nodes, weights = normal_quadrature(self.quadrature_nodes if self.disturbance_std else 1)
        self.register_buffer("nodes", torch.tensor(nodes, **f64))
        self.register_buffer("node_weights", torch.tensor(weights, **f64))
        #: the drawn plants the value table is for, ``(P, 6)`` (per-plant mode), and its solves.
        self._plants: torch.Tensor | None = None
        self.solves = 0
        started = time.perf_counter()
        if per_plant:
            table = torch.zeros(0, self.max_steps + 1, self.n_levels, **f64)
        elif self.disturbance_std > 0:
            table = self._solve_plants(self._fixed_plant())[0]
        else:
            table = self._solve()
        self.register_buffer("value_table", table)
        #: wall time of the backward induction (s; per-plant mode: of the last solve).
        self.solve_seconds = time.perf_counter() - started

    # ------------------------------------------------------------------ solving
    def _solve(self) -> torch.Tensor:
        """Backward induction: ``value[t, i]`` is ``V_t`` (a return, <= 0 here) at level node ``i``."""
        n, horizon = self.n_levels, self.max_steps
        levels = torch.linspace(
            0.0, self.level_max, n, dtype=torch.float64, device=self.inflow_grid.device
        )
        # The transition does not depend on t, so its interpolation weights are computed once.
        arrival = self._dynamics(levels.unsqueeze(-1), self.inflow_grid.unsqueeze(0))
        lower, weight = self._bracket(arrival)
        lower = lower.reshape(-1)
        value = torch.zeros(horizon + 1, n, dtype=torch.float64, device=levels.device)
        rewards: dict[float, torch.Tensor] = {}  # the schedule is mostly constant: reuse r_t
        for t in range(horizon - 1, -1, -1):
            setpoint = float(self.setpoint_schedule[t])
            if setpoint not in rewards:
                rewards[setpoint] = self._reward_of(arrival, self.inflow_grid, setpoint)
            following = value[t + 1]
            # V(h') = V[lo] + w * (V[lo + 1] - V[lo]), written in place: this loop is the solve time.
            slope = following[1:] - following[:-1]
            q = following.index_select(0, lower).view_as(weight)
            q += rewards[setpoint]
            q.addcmul_(weight, slope.index_select(0, lower).view_as(weight))
            value[t] = q.amax(dim=-1)
        return value

    def _fixed_plant(self) -> torch.Tensor:
        """The fixed plant as one row of the per-plant description (see :meth:`_plants_of`)."""
        sp = float(self.setpoint_schedule[0])
        never = float(self.max_steps + 1)
        row = [self.area, self.outlet_coefficient, self.disturbance_std, never, sp, sp]
        return torch.tensor([row], dtype=torch.float64, device=self.inflow_grid.device)

    def _schedules(self, plants: torch.Tensor) -> torch.Tensor:
        """Each plant's setpoint at each step (m), ``(P, T + 1)``."""
        steps = torch.arange(self.max_steps + 1, device=plants.device, dtype=torch.float64)
        if self.setpoint_drawn or not self.per_plant:
            base = plants[:, 5:6].expand(-1, steps.numel())
        else:
            base = self.setpoint_schedule.unsqueeze(0).expand(plants.shape[0], -1)
        return torch.where(steps >= plants[:, 3:4], plants[:, 4:5], base)

    def _solve_plants(self, plants: torch.Tensor) -> torch.Tensor:
        """The value tables ``(P, T + 1, L)`` of the plants ``(P, 6)`` (see :meth:`_plants_of`)."""
        levels = torch.linspace(
            0.0, self.level_max, self.n_levels, dtype=torch.float64, device=plants.device
        )
        return solve_plants(
            levels,
            self.inflow_grid,
            self._schedules(plants),
            area=plants[:, 0],
            outlet_coefficient=plants[:, 1],
            disturbance_std=plants[:, 2],
            dt=self.dt,
            level_max=self.level_max,
            inflow_penalty=self.inflow_penalty,
            quadrature_nodes=self.quadrature_nodes,
        )

    def _plants_of(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The drawn plants of ``tensordict``, one row each, float64 ``(P, 6)``:
        ``[area, outlet coefficient, disturbance std, step at, setpoint after, setpoint before]``.

        The setpoint before the step is the one in force while the step is ahead; once it is
        past, only the setpoint after matters for the future, and it stands in for both.
        """

        def read(key: str) -> torch.Tensor:
            return tensordict.get(key).reshape(-1).to(torch.float64)

        step_at, after = read("setpoint_step_at"), read("setpoint_after_step")
        before = torch.where(read("step_count") < step_at, read("setpoint"), after)
        keys = ("area", "outlet_coefficient", "inflow_disturbance_std")
        return torch.stack([*(read(k) for k in keys), step_at, after, before], dim=-1)

    def _prepare(self, tensordict: TensorDictBase) -> None:
        """Per-plant mode: solve for the plants of ``tensordict`` unless they are the last ones."""
        plants = self._plants_of(tensordict)
        if self._plants is not None and plants.shape == self._plants.shape:
            # The same plants, later in their episodes: past its setpoint step a plant's "before"
            # column reads the setpoint after, and the table solved before still holds.
            same = plants[:, :5] == self._plants[:, :5]
            ahead = tensordict.get("step_count").reshape(-1) < plants[:, 3]
            same_before = (plants[:, 5] == self._plants[:, 5]) | ~ahead
            if bool(same.all()) and bool(same_before.all()):
                return
        started = time.perf_counter()
        self.value_table = self._solve_plants(plants)
        self.solve_seconds = time.perf_counter() - started
        self._plants = plants
        self.solves += 1

    def _bracket(self, level: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Lower node index and interpolation weight of ``level`` (m) on the level grid."""
        position = level / self.level_step
        lower = position.floor().clamp(0, self.n_levels - 2)
        return lower.to(torch.int64), position - lower

    def _value_at(
        self, step: torch.Tensor, level: torch.Tensor, row: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``V_step(level)`` by linear interpolation (``step``, ``level``, ``row`` broadcast)."""
        lower, weight = self._bracket(level)
        flat = self.value_table.reshape(-1)
        index = step * self.n_levels + lower
        if row is not None:
            index = index + row * ((self.max_steps + 1) * self.n_levels)
        return flat[index] * (1 - weight) + flat[index + 1] * weight

    # ------------------------------------------------------------------ lookahead
    def _q_values(
        self,
        level: torch.Tensor,
        setpoint: torch.Tensor,
        step: torch.Tensor,
        inflow: torch.Tensor,
        plant: tuple[torch.Tensor, ...] | None = None,
    ) -> torch.Tensor:
        """``Q(h, F)`` (a return) of plants ``(b,)`` at inflows ``(b, m)`` or ``(m,)`` m^3/s.

        ``plant``: ``(row, area, outlet coefficient, disturbance std)`` of each plant, ``(b,)``
        (``None``: the fixed, undisturbed plant, through the env's own dynamics and reward).
        """
        following = (step + 1).clamp(max=self.max_steps).unsqueeze(-1)
        if plant is None:
            arrival = self._dynamics(level.unsqueeze(-1), inflow)
            reward = self._reward_of(arrival, inflow, setpoint.unsqueeze(-1))
            return reward + self._value_at(following, arrival)
        row, area, outlet, std = (x.unsqueeze(-1).unsqueeze(-1) for x in plant)
        inflow = inflow.expand(level.shape[0], -1) if inflow.ndim == 1 else inflow
        actual = (inflow.unsqueeze(-1) + std * self.nodes).clamp(min=0.0)
        arrival = tank_dynamics(
            level.reshape(-1, 1, 1),
            actual,
            area=area,
            outlet_coefficient=outlet,
            dt=self.dt,
            level_max=self.level_max,
        )
        sp = setpoint.reshape(-1, 1, 1)
        reward = -((arrival - sp) ** 2) - self.inflow_penalty * inflow.unsqueeze(-1) ** 2
        total = reward + self._value_at(following.unsqueeze(-1), arrival, row)
        return (total * self.node_weights).sum(-1)

    def _lookahead(
        self,
        level: torch.Tensor,
        setpoint: torch.Tensor,
        step: torch.Tensor,
        plant: tuple[torch.Tensor, ...] | None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Best ``(value, inflow, grid index)`` of each plant (flat float64 / int64 tensors)."""
        grid = self.inflow_grid
        q = self._q_values(level, setpoint, step, grid, plant)
        index = q.argmax(dim=-1)  # the first maximum: ties go to the lowest inflow
        value = q.gather(-1, index.unsqueeze(-1)).squeeze(-1)
        inflow = grid[index]
        if self.refine_points > 1:
            # The interpolated V is piecewise smooth in F: a finer local search gains a little.
            offsets = torch.linspace(
                -self.inflow_step, self.inflow_step, self.refine_points, dtype=grid.dtype
            ).to(grid.device)
            local = (inflow.unsqueeze(-1) + offsets).clamp(0.0, self.max_inflow)
            q_local = self._q_values(level, setpoint, step, local, plant)
            best_local = q_local.argmax(dim=-1, keepdim=True)
            refined_value = q_local.gather(-1, best_local).squeeze(-1)
            better = refined_value > value
            inflow = torch.where(better, local.gather(-1, best_local).squeeze(-1), inflow)
            value = torch.where(better, refined_value, value)
        return value, inflow, index

    def _evaluate(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, ...]:
        level = tensordict.get("level").reshape(-1).to(torch.float64)
        setpoint = tensordict.get("setpoint").reshape(-1).to(torch.float64)
        step = tensordict.get("step_count").reshape(-1).to(torch.int64).clamp(min=0)
        plant = None
        if self.per_plant:
            self._prepare(tensordict)
            rows = torch.arange(level.numel(), device=level.device)
            plant = (rows, *self._plants[:, :3].unbind(-1))
        elif self.disturbance_std > 0:
            fixed = self._fixed_plant()[0]
            zero = torch.zeros_like(step)
            plant = (zero, *(torch.full_like(level, float(v)) for v in fixed[:3]))
        width = max(self.inflow_grid.numel(), self.refine_points, 1) * self.nodes.numel()
        rows = max(1, _CHUNK_ELEMENTS // width)
        parts = [
            self._lookahead(
                level[i : i + rows],
                setpoint[i : i + rows],
                step[i : i + rows],
                None if plant is None else tuple(x[i : i + rows] for x in plant),
            )
            for i in range(0, level.numel(), rows)
        ]
        return tuple(torch.cat(column) for column in zip(*parts, strict=True))

    def act(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Optimal inflow (continuous: ``(*batch, 1)`` m^3/s) or flow-rate index (int64 ``batch``)."""
        _, inflow, index = self._evaluate(tensordict)
        if self.continuous:
            return inflow.to(self.action_dtype).reshape(*tensordict.batch_size, 1)
        return index.reshape(tensordict.batch_size)

    def optimal_return(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Optimal undiscounted return-to-go (float64, shape ``batch``) of the states in ``tensordict``.

        It is the one-step lookahead value at the exact level, ``max_F Q_t(h, F)``, the same
        quantity the policy maximises, so it is consistent with the policy's realised return
        (in expectation, where the inflow is disturbed).
        """
        value, _, _ = self._evaluate(tensordict)
        return value.reshape(tensordict.batch_size)


def _grid_sizes(
    env, n_levels: int | None, n_inflows: int | None, quadrature_nodes: int | None, *, oracle: bool
) -> tuple[int, int, int]:
    """:class:`TankOptimal`'s grids for ``env`` (the defaults where ``None``), checked."""
    if not isinstance(env, TankLevelEnv):
        raise ValueError(
            f"TankOptimal needs a tank env, got {getattr(env, 'name', env)!r}: "
            "use rl4eng.plants.plant_of(env).optimum(env) to pick the right optimum"
        )
    if env.measurement_noisy and not oracle:
        raise ValueError(
            "TankOptimal solves the tank that reads its level (the deterministic tank only, "
            "or one with inflow disturbance), but measurement noise is on: set "
            "measurement_noise_std to 0, or pass oracle=True for the DP reading the true level"
        )
    per_plant = env.varies
    continuous = env.action_mode == "continuous"
    if n_levels is None:
        n_levels = (201 if per_plant else 2001) if continuous else (2001 if per_plant else 8001)
    if n_inflows is None:
        n_inflows = 21 if per_plant else 201
    if quadrature_nodes is None:
        quadrature_nodes = 1 if per_plant else 7
    if int(n_levels) < 2 or int(n_inflows) < 2 or int(quadrature_nodes) < 1:
        raise ValueError(
            f"n_levels={n_levels!r}, n_inflows={n_inflows!r} and quadrature_nodes="
            f"{quadrature_nodes!r} are invalid: the grids need >= 2 nodes, the quadrature >= 1"
        )
    return n_levels, n_inflows, quadrature_nodes
