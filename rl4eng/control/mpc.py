"""Certainty-equivalent receding-horizon control (MPC) of any plant from its :class:`StepModel`.

At every step each plant plans the action sequence over the next ``horizon`` steps that maximises
the model's return from its present state (no terminal cost; the window ends at the episode's end
where that comes first), applies the first action and plans again at the next step. The model is
taken as exact (certainty equivalence): the controller reads the true state.

**Small states (1-2 dimensions): exact DP over the horizon.** The ``horizon``-step problem is
solved by the grid DP of :mod:`rl4eng.control.dp` (same grids, same multilinear interpolation,
same one-step lookahead at the true state with a local refinement of a continuous action), so the
first move is the exact one up to the grids:

* a ``time_invariant`` model is solved **once**: the tables of 1 to ``horizon`` steps to go serve
  every step (a plant at step ``t`` reads the ``min(horizon, T - t)``-steps-to-go table);
* otherwise the windows starting at every step are solved when a plant first needs one, in one
  backward pass (:func:`~rl4eng.control.dp.solve_windows`): the grid's transitions at step ``t``
  are computed once for every window that holds ``t``, not once per window, with the same
  tables as ``T`` separate solves, in a quarter of their time (the heated room of
  ``tests/plants``, 48 windows of 12 steps on 501 x 201 transitions: 1.25 s against 5.6 s on
  one loaded core). Where those tables would pass 256 MB, the window starting at ``t`` is solved
  alone when a plant first reaches ``t``, and cached.

With ``horizon >= T`` and a time-invariant model this is the DP optimum itself.

**Larger states: TorchRL's cross-entropy planner** (:class:`torchrl.modules.planners.CEMPlanner`)
on a stateless env made from the model (:class:`StepModelEnv`, actions normalised to ``[-1, 1]``,
the model stepped in float32, the declared plants' own precision: ``cem_dtype``):
``optim_steps`` rounds of ``num_candidates`` sampled action sequences, refitted to the ``top_k``
best (defaults 8, 256, 32). It is a sampling planner: approximate, and random (seeded per policy).
A discrete action set is planned over its range and the nearest value applied. (TorchRL's
``MPPIPlanner`` needs a learnt value estimator, which a declared plant does not have.)
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.modules.planners import CEMPlanner

from rl4eng.control.dp import (
    MAX_STATE_DIMS,
    DPSolution,
    shifted,
    solve,
    solve_windows,
    window_table_size,
)
from rl4eng.control.model import StepModel
from rl4eng.control.pid import nearest_index
from rl4eng.policy import FixedPolicy

__all__ = ["MPC", "StepModelEnv"]

#: the most float64 entries of the value tables solved at once for every window (256 MB).
_WINDOW_TABLES = 1 << 25


class StepModelEnv(EnvBase):
    """A stateless TorchRL env of a :class:`StepModel`, for TorchRL's planners.

    Not batch-locked: it steps whatever batch of states it is given. Keys: ``"state"``
    (``(..., n_state)`` of ``dtype``, the model's state), ``"step_count"`` (``(..., 1)`` int64)
    and ``"action"`` in ``[-1, 1]`` per entry (mapped linearly onto ``[action_low,
    action_high]``); steps past the model's horizon earn no reward (never ``done``: it has no
    states to reset to).

    Args:
        model: the plant's one-step model.
        dtype: the floating type the model is stepped in (states, actions, rewards).
    """

    batch_locked = False

    def __init__(self, model: StepModel, *, dtype: torch.dtype = torch.float64) -> None:
        super().__init__(batch_size=torch.Size([]))
        self.model = model
        self.dtype = dtype
        self.observation_spec = Composite(
            state=Unbounded((model.n_state,), dtype=dtype),
            step_count=Unbounded((1,), dtype=torch.int64),
        )
        self.action_spec = Bounded(-1.0, 1.0, (model.n_action,))
        self.reward_spec = Unbounded((1,), dtype=dtype)

    def physical(self, action: torch.Tensor, dtype: torch.dtype | None = None) -> torch.Tensor:
        """The actuator values (model units, ``dtype`` or the env's) of actions in ``[-1, 1]``."""
        dtype = dtype or self.dtype
        low = self.model.action_low.to(dtype)
        high = self.model.action_high.to(dtype)
        return low + (action.to(dtype).clamp(-1.0, 1.0) + 1.0) / 2.0 * (high - low)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        raise RuntimeError("StepModelEnv is stepped from given states; it draws none itself")

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        shape = tensordict.batch_size
        state = tensordict.get("state").to(self.dtype).reshape(-1, self.model.n_state)
        step = tensordict.get("step_count").reshape(-1)
        action = self.physical(tensordict.get("action")).reshape(-1, self.model.n_action)
        arrival, reward = self.model.step(state, action, step.clamp(max=self.model.horizon - 1))
        # Past the episode's end a step earns nothing. It is not flagged done: TorchRL's rollout
        # would reset a done candidate, and this env has no states of its own to reset to.
        reward = torch.where(step < self.model.horizon, reward.reshape(-1).to(self.dtype), 0.0)
        following = step + 1
        done = torch.zeros((*shape, 1), dtype=torch.bool)
        return TensorDict(
            {
                "state": arrival.to(self.dtype).reshape(*shape, -1),
                "step_count": following.reshape(*shape, 1),
                "reward": reward.reshape(*shape, 1),
                "done": done,
                "terminated": done.clone(),
            },
            batch_size=shape,
        )

    def _set_seed(self, seed: int | None) -> None:
        """Nothing to seed: the model is deterministic."""


class MPC(FixedPolicy):
    """Receding-horizon controller of a :class:`StepModel` (see the module docstring).

    Reads the model's state keys (each ``(*batch, 1)``) and ``step_count``; writes the action in
    the env's format (continuous ``(*batch, n_action)``; discrete: the index ``(*batch,)`` into
    the model's ``action_values``).

    Args:
        model: the plant's one-step model.
        env: the env it acts on (its action spec).
        horizon: planning window in steps (>= 1).
        planner: ``"dp"`` (1-2 state dimensions), ``"cem"`` (TorchRL's CEM planner) or
            ``"auto"`` (DP where the state is small enough, else CEM).
        points: DP grid nodes per state dimension.
        action_points: DP action grid of a continuous actuator (see :func:`~rl4eng.control.dp.solve`).
        refine_points: DP local re-search of a continuous action.
        optim_steps: CEM rounds per step.
        num_candidates: CEM action sequences sampled per round.
        top_k: CEM elite size.
        seed: seed of the CEM planner's sampling.
        cem_dtype: the floating type the CEM planner steps the model in. float32 by default,
            the precision the declared plants' envs step in; float64 triples the cost of a
            model step with square roots (a three-tank cascade: 12.7 ms against 3.9 ms for
            51,200 rows on one CPU thread) and only refines the ranking of sampled sequences.

    Raises:
        ValueError: a horizon below 1, an unknown planner, or ``"dp"`` for a state of more than
            two dimensions.
    """

    def __init__(
        self,
        model: StepModel,
        env,
        *,
        horizon: int = 20,
        planner: Literal["auto", "dp", "cem"] = "auto",
        points: int | Sequence[int] = 201,
        action_points: int | None = None,
        refine_points: int = 21,
        optim_steps: int = 8,
        num_candidates: int = 256,
        top_k: int = 32,
        seed: int = 0,
        cem_dtype: torch.dtype = torch.float32,
    ) -> None:
        if int(horizon) < 1:
            raise ValueError(f"horizon={horizon!r} is invalid: the MPC plans >= 1 step ahead")
        if planner not in ("auto", "dp", "cem"):
            raise ValueError(f"planner={planner!r} is invalid: choose 'auto', 'dp' or 'cem'")
        small = model.n_state <= MAX_STATE_DIMS
        if planner == "dp" and not small:
            raise ValueError(
                f"planner='dp' solves states of at most {MAX_STATE_DIMS} dimensions, this one has "
                f"{model.n_state}: use planner='cem'"
            )
        super().__init__(in_keys=[*model.state_names, "step_count"])
        self.model = model
        self.horizon = int(horizon)
        self.planner = (
            "dp" if planner == "auto" and small else ("cem" if planner == "auto" else planner)
        )
        self.discrete = model.discrete_for(env)
        self.action_dtype = env.action_spec.dtype
        self._dp_options = {
            "points": points,
            "action_points": action_points,
            "refine_points": refine_points,
        }
        #: DP solutions by the step their window starts at (-1: the time-invariant one).
        self.solutions: dict[int, DPSolution] = {}
        #: the CEM planner's rounds per step, sequences per round and elite (``planner="cem"``).
        self.cem_options = {
            "optim_steps": int(optim_steps),
            "num_candidates": int(num_candidates),
            "top_k": int(top_k),
        }
        if self.planner == "cem":
            self.model_env = StepModelEnv(model, dtype=cem_dtype)
            self._cem = CEMPlanner(
                self.model_env,
                planning_horizon=self.horizon,
                **self.cem_options,
            )
            self.seed = int(seed)
            self._generator_state = torch.Generator().manual_seed(self.seed).get_state()

    # ------------------------------------------------------------------ DP
    def _solution(self, start: int) -> tuple[DPSolution, int]:
        """The DP of the window starting at ``start`` and the step index to read it at."""
        remaining = self.model.horizon - start
        if self.model.time_invariant:
            if -1 not in self.solutions:
                length = min(self.horizon, self.model.horizon)
                window = shifted(self.model, 0, length)
                self.solutions[-1] = solve(window, **self._dp_options)
            solution = self.solutions[-1]
            # The table of min(horizon, T - t) steps to go.
            return solution, solution.horizon - min(solution.horizon, remaining)
        if start not in self.solutions:
            if not self.solutions and (
                window_table_size(self.model, self.horizon, self._dp_options["points"])
                <= _WINDOW_TABLES
            ):
                # Every window at once: each step's transitions serve all windows holding it.
                self.solutions.update(solve_windows(self.model, self.horizon, **self._dp_options))
            else:
                window = shifted(self.model, start, min(self.horizon, remaining))
                self.solutions[start] = solve(window, **self._dp_options)
        return self.solutions[start], 0

    def _dp_act(self, state: torch.Tensor, step: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        step = step.clamp(0, self.model.horizon - 1)
        action = torch.zeros(state.shape[0], self.model.n_action, dtype=torch.float64)
        index = torch.zeros(state.shape[0], dtype=torch.int64)
        for start in step.unique().tolist():
            rows = step == start
            solution, at = self._solution(int(start))
            _, best, best_index = solution.lookahead(state[rows], at)
            action[rows], index[rows] = best, best_index
        return action, index

    # ------------------------------------------------------------------ CEM
    def _cem_act(
        self, state: torch.Tensor, step: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        td = TensorDict(
            {"state": state.to(self.model_env.dtype), "step_count": step.reshape(-1, 1)},
            batch_size=[state.shape[0]],
        )
        # The planner samples from torch's global generator: run it on this policy's own stream,
        # so its actions are reproducible, and leave the global stream as it was.
        with torch.random.fork_rng():
            generator = torch.Generator()
            generator.set_state(self._generator_state)
            torch.manual_seed(int(torch.randint(2**62, (), generator=generator)))
            self._generator_state = generator.get_state()
            normalised = self._cem.planning(td)
        action = self.model_env.physical(normalised, torch.float64)
        index = torch.zeros(state.shape[0], dtype=torch.int64)
        if self.discrete:
            values = self.model.action_values.to(torch.float64)
            index = (action.unsqueeze(1) - values.unsqueeze(0)).abs().sum(-1).argmin(-1)
            if values.shape[-1] == 1:
                index = nearest_index(action[:, 0], values[:, 0])
            action = values[index]
        return action, index

    def reset_seed(self) -> None:
        """Restart the CEM planner's random stream (the harness calls it before an evaluation)."""
        if self.planner == "cem":
            self._generator_state = torch.Generator().manual_seed(self.seed).get_state()

    # ------------------------------------------------------------------ the policy
    def act(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The first planned action of every plant of ``tensordict``."""
        columns = [
            tensordict.get(name).reshape(-1).to(torch.float64) for name in self.model.state_names
        ]
        state = torch.stack(columns, dim=-1)
        step = tensordict.get("step_count").reshape(-1).to(torch.int64)
        if self.planner == "dp":
            action, index = self._dp_act(state, step)
        else:
            action, index = self._cem_act(state, step)
        if self.discrete:
            return index.reshape(tensordict.batch_size)
        return action.to(self.action_dtype).reshape(*tensordict.batch_size, -1)
