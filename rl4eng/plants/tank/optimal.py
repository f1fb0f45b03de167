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
"""

from __future__ import annotations

import time

import torch
from tensordict import TensorDictBase

from rl4eng.plants.tank.env import TankLevelEnv
from rl4eng.policy import FixedPolicy

__all__ = ["TankOptimal"]

#: at most this many (plant, inflow) pairs are evaluated at once (bounds the memory of act()).
_CHUNK_ELEMENTS = 1 << 21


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
        env: a deterministic :class:`~rl4eng.plants.tank.env.TankLevelEnv` of any batch size.
        n_levels: nodes of the level grid on ``[0, level_max]`` (>= 2). Default: 2001 in
            continuous mode (5 mm apart); 8001 in discrete mode (1.25 mm apart), where the value
            function has more kinks (the five rates cannot hold a level exactly) and five actions
            make the finer grid cheap.
        n_inflows: nodes of the inflow grid on ``[0, max_inflow]`` in continuous mode (>= 2;
            ignored in discrete mode, which uses the env's ``flow_rates``).
        refine_points: in continuous mode, the policy re-searches this many inflows spaced a
            tenth of the grid step around the best grid inflow (0 or 1: no refinement).

    Raises:
        ValueError: if ``env`` is not a tank, is stochastic (measurement noise or inflow
            disturbance), or a grid size is below 2.
    """

    def __init__(
        self,
        env: TankLevelEnv,
        *,
        n_levels: int | None = None,
        n_inflows: int = 201,
        refine_points: int = 21,
    ) -> None:
        if getattr(env, "name", None) != "tank":
            raise ValueError(
                f"TankOptimal needs a tank env, got {getattr(env, 'name', env)!r}: "
                "use rl4eng.plants.plant_of(env).optimum(env) to pick the right optimum"
            )
        if env.stochastic:
            raise ValueError(
                "TankOptimal solves the deterministic tank only, but measurement_noise_std="
                f"{env.measurement_noise_std} and inflow_disturbance_std="
                f"{env.inflow_disturbance_std}: set both to 0 for the optimum"
            )
        if n_levels is None:
            n_levels = 2001 if env.action_mode == "continuous" else 8001
        if int(n_levels) < 2 or int(n_inflows) < 2:
            raise ValueError(
                f"n_levels={n_levels!r} and n_inflows={n_inflows!r} are invalid: both must be >= 2"
            )
        super().__init__(in_keys=["level", "setpoint", "step_count"])
        self.continuous = env.action_mode == "continuous"
        self.max_steps = int(env.max_steps)
        self.level_max = float(env.level_max)
        self.n_levels = int(n_levels)
        #: distance between level nodes (m).
        self.level_step = self.level_max / (self.n_levels - 1)
        self.refine_points = int(refine_points) if self.continuous else 0
        self.action_dtype = env.action_spec.dtype
        # Bound methods, not the env: an EnvBase is an nn.Module and must not become a submodule.
        self._dynamics = env.dynamics
        self._reward_of = env.reward_of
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
        started = time.perf_counter()
        self.register_buffer("value_table", self._solve())
        #: wall time of the backward induction (s).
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

    def _bracket(self, level: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Lower node index and interpolation weight of ``level`` (m) on the level grid."""
        position = level / self.level_step
        lower = position.floor().clamp(0, self.n_levels - 2)
        return lower.to(torch.int64), position - lower

    def _value_at(self, step: torch.Tensor, level: torch.Tensor) -> torch.Tensor:
        """``V_step(level)`` by linear interpolation (``step`` and ``level`` broadcast)."""
        lower, weight = self._bracket(level)
        flat = self.value_table.reshape(-1)
        index = step * self.n_levels + lower
        return flat[index] * (1 - weight) + flat[index + 1] * weight

    # ------------------------------------------------------------------ lookahead
    def _q_values(
        self, level: torch.Tensor, setpoint: torch.Tensor, step: torch.Tensor, inflow: torch.Tensor
    ) -> torch.Tensor:
        """``Q(h, F)`` (a return) of plants ``(b,)`` at inflows ``(b, m)`` or ``(m,)`` m^3/s."""
        arrival = self._dynamics(level.unsqueeze(-1), inflow)
        following = (step + 1).clamp(max=self.max_steps).unsqueeze(-1)
        reward = self._reward_of(arrival, inflow, setpoint.unsqueeze(-1))
        return reward + self._value_at(following, arrival)

    def _lookahead(
        self, level: torch.Tensor, setpoint: torch.Tensor, step: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Best ``(value, inflow, grid index)`` of each plant (flat float64 / int64 tensors)."""
        grid = self.inflow_grid
        q = self._q_values(level, setpoint, step, grid)
        index = q.argmax(dim=-1)  # the first maximum: ties go to the lowest inflow
        value = q.gather(-1, index.unsqueeze(-1)).squeeze(-1)
        inflow = grid[index]
        if self.refine_points > 1:
            # The interpolated V is piecewise smooth in F: a finer local search gains a little.
            offsets = torch.linspace(
                -self.inflow_step, self.inflow_step, self.refine_points, dtype=grid.dtype
            ).to(grid.device)
            local = (inflow.unsqueeze(-1) + offsets).clamp(0.0, self.max_inflow)
            q_local = self._q_values(level, setpoint, step, local)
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
        rows = max(1, _CHUNK_ELEMENTS // max(self.inflow_grid.numel(), self.refine_points, 1))
        parts = [
            self._lookahead(level[i : i + rows], setpoint[i : i + rows], step[i : i + rows])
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
        quantity the policy maximises, so it is consistent with the policy's realised return.
        """
        value, _, _ = self._evaluate(tensordict)
        return value.reshape(tensordict.batch_size)
