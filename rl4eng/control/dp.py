"""The optimum of a declared plant: finite-horizon dynamic programming on a grid of its state.

For a :class:`~rl4eng.control.model.StepModel` with horizon ``T``, ``V_T = 0`` (no terminal cost)
and, backwards for ``t = T - 1, ..., 0``::

    Q_t(x, a) = r_t(x, a) + V_{t+1}(x'),      (x', r_t(x, a)) = model.step(x, a, t)
    V_t(x)    = max_a Q_t(x, a)

``V_t`` is tabulated in float64 on a uniform grid over the state box ``[state_low, state_high]``
(1 or 2 state dimensions; ``points`` nodes per dimension) and read between nodes by linear (1-D) or
bilinear (2-D) interpolation. The actions searched are the discrete set ``model.action_values``, or
for a continuous actuator a uniform grid of ``action_points`` values per action dimension (default
201 for one actuator, 21 per dimension for several).

The policy does not interpolate a policy table. As the tank's optimum
(:mod:`rl4eng.plants.tank.optimal`) does, at each step it evaluates ``Q_t(x, a)`` at the plant's
*true* state for every action of the grid (with the model's own step and the interpolated
``V_{t+1}``), then, for a continuous actuator, re-searches ``refine_points`` actions spaced a tenth
of the grid step around the best one, and takes the best (ties: the first, i.e. the lowest action).
The realised return then differs from :meth:`DPSolution.lookahead`'s value only by the
interpolation error of ``V``, which :func:`refine_check` measures.

**Accuracy.** The value is approximate through the state grid and the action grid only; on the
chapter tank the default grids of its own optimum (2001 levels x 201 inflows) give the same
optimal mean return as :class:`~rl4eng.plants.tank.optimal.TankOptimal` to 1e-4 (a test checks
it). :func:`refine_check` halves the grid step and calls the optimum "exact" only where that moves
the optimal mean return over the given starts by less than 1e-3 of (optimum - reference).

**Cost.** ``T * N * K`` transitions for ``N`` grid nodes and ``K`` actions, in chunks of at most
``2**21``; a ``time_invariant`` model's transitions are computed once (where they fit in
``2**24`` corner entries) and only the value gathers repeat. The tank's 2001 x 201 grid over 100
steps takes 0.33 s of CPU on one thread (the tank's own DP: 0.28 s).
More than two state dimensions raise :class:`TooManyStatesError` (the grid would grow as
``points**d``): the caller says the plant has no optimum.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from rl4eng.control.model import StepModel
from rl4eng.policy import FixedPolicy

__all__ = [
    "MAX_STATE_DIMS",
    "DPPolicy",
    "DPSolution",
    "Refinement",
    "TooManyStatesError",
    "refine_check",
    "shifted",
    "solve",
    "solve_windows",
]

#: the largest state the grid DP solves (the grid grows as points ** dims).
MAX_STATE_DIMS = 2
#: at most this many (state, action) transitions are evaluated at once.
_CHUNK = 1 << 21
#: at most this many (transition, corner) entries are kept between steps of a time-invariant model.
_CACHE_ELEMENTS = 1 << 24
#: (transition, corner) entries x steps from which a backward pass shows a progress bar (tens of
#: seconds on a CPU core: a DC motor's 101 x 101 grid, 201 voltages, 60 steps is 4.9e8).
_PROGRESS_ENTRIES = 1 << 28
#: the relative change of the optimal mean return below which the grid counts as exact.
EXACT_TOLERANCE = 1e-3


class TooManyStatesError(ValueError):
    """The state has more dimensions than the grid DP solves (the plant has no optimum)."""


def _default_action_points(n_action: int) -> int:
    return 201 if n_action == 1 else 21


def _points_tuple(points: int | Sequence[int], n_state: int) -> tuple[int, ...]:
    counts = (int(points),) * n_state if isinstance(points, int) else tuple(int(p) for p in points)
    if len(counts) != n_state or any(p < 2 for p in counts):
        raise ValueError(
            f"points={points!r} is invalid: give one count >= 2 (every dimension) or {n_state} "
            "counts >= 2, one per state"
        )
    return counts


def _candidate_actions(model: StepModel, action_points: int | None) -> torch.Tensor:
    """The actions searched, float64 ``(K, n_action)``."""
    if model.action_values is not None:
        return model.action_values.to(torch.float64)
    n = _default_action_points(model.n_action) if action_points is None else int(action_points)
    if n < 2:
        raise ValueError(f"action_points={action_points!r} is invalid: it must be >= 2")
    axes = [
        torch.linspace(float(lo), float(hi), n, dtype=torch.float64)
        for lo, hi in zip(model.action_low, model.action_high, strict=True)
    ]
    return torch.cartesian_prod(*axes).reshape(-1, model.n_action)


@dataclasses.dataclass(frozen=True)
class _Grid:
    """A uniform grid over the state box: ``counts`` nodes per dimension, row-major."""

    low: torch.Tensor  # (d,) float64
    spacing: torch.Tensor  # (d,) float64, distance between nodes
    counts: tuple[int, ...]

    @property
    def size(self) -> int:
        return math.prod(self.counts)

    def nodes(self) -> torch.Tensor:
        """Every node, float64 ``(N, d)``, row-major (the last dimension fastest)."""
        axes = [
            self.low[i] + self.spacing[i] * torch.arange(n, dtype=torch.float64)
            for i, n in enumerate(self.counts)
        ]
        return torch.cartesian_prod(*axes).reshape(-1, len(self.counts))

    def bracket(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Corner nodes and weights of the multilinear interpolation at ``state``.

        Args:
            state: ``(..., d)`` float64 states (inside the box: the model clips them; outside,
                the nearest cell's weights extrapolate).

        Returns:
            int64 ``(2**d, ...)`` flat node indices and float64 ``(2**d, ...)`` weights (summing
            to 1 over the corners).
        """
        indices, weights = self.corners(state)
        return torch.stack(indices), torch.stack(weights)

    def corners(self, state: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """:meth:`bracket` as one tensor per corner (``state.shape[:-1]`` each), unstacked.

        The DP's backups read the corners one by one: stacking them would copy every
        transition's indices and weights once more (a tenth of a 1-D solve's time).
        """
        d = len(self.counts)
        strides = [math.prod(self.counts[i + 1 :]) for i in range(d)]
        index = torch.zeros(state.shape[:-1], dtype=torch.int64, device=state.device)
        fractions = []
        for i, n in enumerate(self.counts):
            position = (state[..., i] - self.low[i]) / self.spacing[i]
            lower = position.floor().clamp(0, n - 2)
            index = index + lower.to(torch.int64) * strides[i]
            fractions.append(position - lower)
        indices, weights = [], []
        for corner in itertools.product((0, 1), repeat=d):
            weight = None
            for i, upper in enumerate(corner):
                factor = fractions[i] if upper else 1 - fractions[i]
                weight = factor if weight is None else weight * factor
            indices.append(index + sum(u * st for u, st in zip(corner, strides, strict=True)))
            weights.append(weight)
        return indices, weights

    def interpolate(
        self, table: torch.Tensor, state: torch.Tensor, row: torch.Tensor | int = 0
    ) -> torch.Tensor:
        """Multilinear interpolation of ``table`` (``(R, N)`` flattened grids) at ``state``.

        Args:
            table: value tables, ``(R, N)``.
            state: ``(..., d)`` float64 states.
            row: which table each state reads (broadcast with ``state[..., 0]``).
        """
        index, weight = self.corners(state)
        row = torch.as_tensor(row, dtype=torch.int64, device=state.device)
        offset = row * self.size
        return _combine(table.reshape(-1), [i + offset for i in index], weight)


def _combine(
    table: torch.Tensor,
    index: Sequence[torch.Tensor] | torch.Tensor,
    weight: Sequence[torch.Tensor] | torch.Tensor,
) -> torch.Tensor:
    """``sum_c weight[c] * table[index[c]]``: one gather and one fused multiply-add per corner.

    ``index`` and ``weight`` hold one tensor per corner (a sequence, or stacked on dim 0).
    """
    shape = index[0].shape
    total = table.index_select(0, index[0].reshape(-1)).view(shape) * weight[0]
    for corner in range(1, len(index)):
        total.addcmul_(weight[corner], table.index_select(0, index[corner].reshape(-1)).view(shape))
    return total


def _grid_of(model: StepModel, points: int | Sequence[int]) -> _Grid:
    if model.n_state > MAX_STATE_DIMS:
        raise TooManyStatesError(
            f"the grid DP solves states of at most {MAX_STATE_DIMS} dimensions, this one has "
            f"{model.n_state} ({', '.join(model.state_names)}): no optimum is computed"
        )
    counts = _points_tuple(points, model.n_state)
    low = model.state_low.to(torch.float64)
    high = model.state_high.to(torch.float64)
    spacing = (high - low) / torch.tensor([n - 1 for n in counts], dtype=torch.float64)
    return _Grid(low=low, spacing=spacing, counts=counts)


class DPSolution:
    """The value tables of a solved :class:`StepModel` and its one-step lookahead.

    Attributes:
        model: the model solved.
        points: grid nodes per state dimension.
        actions: the actions searched, float64 ``(K, n_action)``.
        values: float64 ``(T + 1, N)``: ``V_t`` at the grid nodes (row-major), ``V_T = 0``.
        refine_points: local re-search points of a continuous action (0 or 1: none).
        solve_seconds: wall time of the backward induction (s).
    """

    def __init__(
        self,
        model: StepModel,
        grid: _Grid,
        actions: torch.Tensor,
        values: torch.Tensor,
        refine_points: int,
        solve_seconds: float,
    ) -> None:
        self.model = model
        self._grid = grid
        self.points = grid.counts
        self.actions = actions
        self.values = values
        self.refine_points = int(refine_points) if model.action_values is None else 0
        self.solve_seconds = solve_seconds
        if self.refine_points > 1:
            spacing = (model.action_high - model.action_low).to(torch.float64)
            # The candidates' step per dimension (a single value per dimension: zero width).
            per_dim = round(actions.shape[0] ** (1 / model.n_action))
            self._action_spacing = spacing / max(per_dim - 1, 1)

    @property
    def horizon(self) -> int:
        """Steps per episode of the problem solved."""
        return self.model.horizon

    def value(self, state: torch.Tensor, t: torch.Tensor | int = 0) -> torch.Tensor:
        """``V_t(state)`` interpolated on the grid: float64, ``state.shape[:-1]``.

        Args:
            state: ``(..., n_state)`` states in the model's units.
            t: step index (int or tensor broadcast with ``state[..., 0]``), clamped to ``[0, T]``.
        """
        state = torch.as_tensor(state, dtype=torch.float64)
        step = torch.as_tensor(t, dtype=torch.int64).clamp(0, self.horizon)
        return self._grid.interpolate(self.values, state, step)

    def _q(self, state: torch.Tensor, step: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``Q_t(x, a)`` of states ``(B, d)`` at actions ``(B, M, n_action)``: ``(B, M)``."""
        batch, m = actions.shape[:2]
        flat_state = state.unsqueeze(1).expand(-1, m, -1).reshape(-1, state.shape[-1])
        flat_step = step.unsqueeze(1).expand(-1, m).reshape(-1)
        model_step = flat_step.clamp(max=self.horizon - 1)
        arrival, reward = self.model.step(
            flat_state, actions.reshape(-1, actions.shape[-1]), model_step
        )
        following = (flat_step + 1).clamp(max=self.horizon)
        future = self._grid.interpolate(self.values, arrival.to(torch.float64), following)
        return (reward.to(torch.float64).reshape(-1) + future).reshape(batch, m)

    def lookahead(
        self, state: torch.Tensor, t: torch.Tensor | int = 0
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The best ``(value, action, index)`` at the true ``state`` by one-step lookahead.

        Args:
            state: ``(B, n_state)`` states.
            t: step index, int or ``(B,)``; past the horizon the one-step reward is maximised.

        Returns:
            float64 ``(B,)`` values ``max_a Q_t(x, a)``, float64 ``(B, n_action)`` actions and
            int64 ``(B,)`` indices into :attr:`actions` of the best grid action (for a discrete
            set: the env's action index).
        """
        state = torch.as_tensor(state, dtype=torch.float64).reshape(-1, self.model.n_state)
        step = torch.as_tensor(t, dtype=torch.int64).clamp(min=0).expand(state.shape[0])
        k = self.actions.shape[0]
        rows = max(1, _CHUNK // max(k, self.refine_points**self.model.n_action, 1))
        parts = [
            self._lookahead(state[i : i + rows], step[i : i + rows])
            for i in range(0, state.shape[0], rows)
        ]
        return tuple(torch.cat(column) for column in zip(*parts, strict=True))

    def _lookahead(self, state, step):
        grid = self.actions.unsqueeze(0).expand(state.shape[0], -1, -1)
        q = self._q(state, step, grid)
        index = q.argmax(dim=-1)  # the first maximum: ties go to the lowest action
        value = q.gather(-1, index.unsqueeze(-1)).squeeze(-1)
        action = self.actions[index]
        if self.refine_points > 1:
            # The interpolated V is piecewise smooth in a: a finer local search gains a little.
            unit = torch.linspace(-1.0, 1.0, self.refine_points, dtype=torch.float64)
            offsets = torch.cartesian_prod(*[unit * s for s in self._action_spacing]).reshape(
                -1, self.model.n_action
            )
            low = self.model.action_low.to(torch.float64)
            high = self.model.action_high.to(torch.float64)
            local = (action.unsqueeze(1) + offsets).clamp(low, high)
            q_local = self._q(state, step, local)
            best = q_local.argmax(dim=-1)
            refined = q_local.gather(-1, best.unsqueeze(-1)).squeeze(-1)
            better = refined > value
            picked = local[torch.arange(local.shape[0]), best]
            action = torch.where(better.unsqueeze(-1), picked, action)
            value = torch.where(better, refined, value)
        return value, action, index

    def mean_return(self, starts: torch.Tensor) -> float:
        """Optimal mean return from the start states ``(S, n_state)`` (their lookahead value)."""
        value, _, _ = self.lookahead(starts, 0)
        return float(value.mean())

    def policy(self, env) -> DPPolicy:
        """The optimal policy of this solution for ``env`` (reads the state keys, writes action)."""
        return DPPolicy(self, env)


class DPPolicy(FixedPolicy):
    """Optimal controller: one-step lookahead on the DP value table at the plant's true state.

    Reads the model's state keys (each ``(*batch, 1)``) and ``step_count``; writes the action in
    the env's format: continuous ``(*batch, n_action)`` in the action spec's dtype, or for a
    discrete action set the int64 index ``(*batch,)`` into ``env.action_values``. It reads the true
    state, so on a plant with noisy measurements it is an oracle bound.

    Args:
        solution: the solved model.
        env: the env it acts on (only its action spec is read).
    """

    def __init__(self, solution: DPSolution, env) -> None:
        super().__init__(in_keys=[*solution.model.state_names, "step_count"])
        self.solution = solution
        self.discrete = solution.model.discrete_for(env)
        self.action_dtype = env.action_spec.dtype

    def _state(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        columns = [
            tensordict.get(name).reshape(-1).to(torch.float64)
            for name in self.solution.model.state_names
        ]
        step = tensordict.get("step_count").reshape(-1).to(torch.int64)
        return torch.stack(columns, dim=-1), step

    def act(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The optimal action of every plant of ``tensordict``."""
        state, step = self._state(tensordict)
        _, action, index = self.solution.lookahead(state, step)
        if self.discrete:
            return index.reshape(tensordict.batch_size)
        return action.to(self.action_dtype).reshape(*tensordict.batch_size, -1)

    def optimal_return(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Optimal return-to-go (float64, shape ``batch``) of the states in ``tensordict``."""
        state, step = self._state(tensordict)
        value, _, _ = self.solution.lookahead(state, step)
        return value.reshape(tensordict.batch_size)


def solve(
    model: StepModel,
    points: int | Sequence[int] = 201,
    *,
    action_points: int | None = None,
    refine_points: int = 21,
) -> DPSolution:
    """Backward induction of ``model`` over a uniform grid of its state.

    Args:
        model: the plant's one-step model (1 or 2 state dimensions).
        points: grid nodes per state dimension (one count for all, or one per dimension; >= 2).
        action_points: continuous actuator only: grid values per action dimension (>= 2; default
            201 for one actuator, 21 per dimension for several).
        refine_points: continuous actuator only: local re-search points per action dimension at
            run time, spanning one grid step either side of the best grid action (0 or 1: none).

    Returns:
        The value tables and the lookahead policy.

    Raises:
        TooManyStatesError: more than :data:`MAX_STATE_DIMS` state dimensions.
        ValueError: a grid count below 2.
    """
    grid = _grid_of(model, points)
    actions = _candidate_actions(model, action_points)
    started = time.perf_counter()
    transitions = _Transitions(model, grid, actions)
    values = torch.zeros(model.horizon + 1, grid.size, dtype=torch.float64)
    # A model that does not read t has the same transitions at every step: tabulate their
    # interpolation corners and rewards once (where they fit in memory), as the tank's DP does.
    cache = model.time_invariant and transitions.entries <= _CACHE_ELEMENTS
    cached: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []
    # A bar on a terminal (tqdm's disable=None: none in logs and pipes) where the pass is long.
    steps = tqdm(
        range(model.horizon - 1, -1, -1),
        desc=f"optimum: DP over {grid.size:,} nodes x {actions.shape[0]} actions",
        unit="step",
        leave=False,
        disable=None if transitions.entries * model.horizon >= _PROGRESS_ENTRIES else True,
    )
    for t in steps:
        for number, (first, last) in enumerate(transitions.chunks):
            if not cache:
                step = transitions(first, last, t)
            else:
                if len(cached) <= number:
                    cached.append(transitions(first, last, t))
                step = cached[number]
            transitions.backup(values[t + 1], values[t], first, last, step)
    steps.close()
    seconds = time.perf_counter() - started
    return DPSolution(model, grid, actions, values, refine_points, seconds)


class _Transitions:
    """The grid's (state, action) transitions of one step, in chunks, and the Bellman backup."""

    def __init__(self, model: StepModel, grid: _Grid, actions: torch.Tensor) -> None:
        self.model, self.grid, self.actions = model, grid, actions
        self.nodes = grid.nodes()
        n, self.k = self.nodes.shape[0], actions.shape[0]
        rows = max(1, _CHUNK // self.k)
        self.chunks = [(first, min(first + rows, n)) for first in range(0, n, rows)]
        #: (transition, corner) entries of one step's interpolation.
        self.entries = n * self.k * 2**model.n_state

    def __call__(self, first: int, last: int, t: int):
        """Interpolation corners, weights and rewards of nodes ``first:last`` at step ``t``."""
        count, k = last - first, self.k
        state = self.nodes[first:last].repeat_interleave(k, dim=0)
        action = self.actions.repeat(count, 1)
        step = torch.full((count * k,), t, dtype=torch.int64)
        arrival, reward = self.model.step(state, action, step)
        index, weight = self.grid.corners(arrival.to(torch.float64))
        return index, weight, reward.to(torch.float64).reshape(-1)

    def backup(self, following, out, first, last, step) -> None:
        """``out[first:last] = max_a r + V(x')`` with ``V`` = ``following`` (one step back)."""
        index, weight, reward = step
        q = _combine(following, index, weight)
        q += reward
        out[first:last] = q.view(last - first, self.k).amax(dim=-1)


def shifted(model: StepModel, start: int, length: int) -> StepModel:
    """The ``length``-step problem of ``model`` that starts at step ``start`` (a window of it)."""

    def step(state, action, t):
        return model.step(state, action, t + start)

    return dataclasses.replace(model, horizon=length, step=step)


def window_table_size(model: StepModel, length: int, points: int | Sequence[int]) -> int:
    """Float64 entries the value tables of every window of :func:`solve_windows` take."""
    counts = _points_tuple(points, model.n_state)
    return sum(min(int(length), model.horizon - s) + 1 for s in range(model.horizon)) * math.prod(
        counts
    )


def solve_windows(
    model: StepModel,
    length: int,
    points: int | Sequence[int] = 201,
    *,
    action_points: int | None = None,
    refine_points: int = 21,
) -> dict[int, DPSolution]:
    """The DP of every window of ``length`` steps of a time-varying ``model``, in one pass.

    Window ``s`` is the problem of steps ``s`` to ``min(s + length, T) - 1`` with no terminal
    value (:func:`shifted`), for ``s = 0, ..., T - 1``: what a receding-horizon controller solves
    at each step. Its solution is the one :func:`solve` gives for that window, value for value
    (the same transitions, the same arithmetic), but the grid's transitions at step ``t`` are
    computed once for all the windows that contain ``t`` instead of once per window (up to
    ``length`` times): the model's step is most of a solve's cost.

    Args:
        model: the plant's one-step model (1 or 2 state dimensions).
        length: steps per window (>= 1), cut at the episode's end.
        points: as for :func:`solve`.
        action_points: as for :func:`solve`.
        refine_points: as for :func:`solve`.

    Returns:
        The solution of each window by its first step ``s`` (ascending).

    Raises:
        TooManyStatesError: more than :data:`MAX_STATE_DIMS` state dimensions.
        ValueError: a grid count below 2 or a length below 1.
    """
    if int(length) < 1:
        raise ValueError(f"length={length!r} is invalid: a window holds >= 1 step")
    grid = _grid_of(model, points)
    actions = _candidate_actions(model, action_points)
    started = time.perf_counter()
    transitions = _Transitions(model, grid, actions)
    horizon = model.horizon
    lengths = [min(int(length), horizon - s) for s in range(horizon)]
    values = [torch.zeros(n + 1, grid.size, dtype=torch.float64) for n in lengths]
    for t in range(horizon - 1, -1, -1):
        # The windows that contain step t, at their own step t - s.
        windows = [s for s in range(max(0, t - int(length) + 1), t + 1) if t < s + lengths[s]]
        for first, last in transitions.chunks:
            step = transitions(first, last, t)
            for s in windows:
                transitions.backup(values[s][t - s + 1], values[s][t - s], first, last, step)
    seconds = time.perf_counter() - started
    return {
        s: DPSolution(
            shifted(model, s, lengths[s]), grid, actions, values[s], refine_points, seconds
        )
        for s in range(horizon)
    }


@dataclasses.dataclass(frozen=True)
class Refinement:
    """The verdict of :func:`refine_check` on a grid.

    Attributes:
        exact: halving the grid step moved the optimal mean return by less than
            ``EXACT_TOLERANCE * |optimum - reference|``.
        points: the grid checked (nodes per dimension).
        change: ``|fine - coarse|`` optimal mean return (the reward's units).
        label: ``"exact"``, or ``"DP on a n-point grid, within x"`` (``x`` = :attr:`change`).
        optimum: the optimal mean return on the grid checked.
        refined: the optimal mean return on the grid with half its step.
        solution: the solution on the grid checked.
    """

    exact: bool
    points: tuple[int, ...]
    change: float
    label: str
    optimum: float
    refined: float
    solution: DPSolution


def refine_check(
    model: StepModel,
    starts: torch.Tensor,
    reference_return: float,
    points: int | Sequence[int] = 201,
    **solve_kwargs,
) -> Refinement:
    """Whether the DP on ``points`` is exact for the table: the refinement rule.

    Solves on ``points`` and on the grid with half its step (``2 n - 1`` nodes per dimension; the
    action grid is kept) and compares the optimal mean returns over ``starts``. "Exact" where the
    change is below ``1e-3 * |optimum - reference_return|``; otherwise the label says
    ``"DP on a n-point grid, within x"``.

    Args:
        model: the plant's one-step model.
        starts: ``(S, n_state)`` start states (the evaluation starts, at ``t = 0``).
        reference_return: mean return of the reference baseline over the same starts.
        points: the grid checked.
        **solve_kwargs: passed to :func:`solve` (``action_points``, ``refine_points``).

    Raises:
        TooManyStatesError: more than :data:`MAX_STATE_DIMS` state dimensions.
    """
    counts = _points_tuple(points, model.n_state) if model.n_state <= MAX_STATE_DIMS else points
    coarse = solve(model, counts, **solve_kwargs)
    fine = solve(model, tuple(2 * n - 1 for n in coarse.points), **solve_kwargs)
    optimum = coarse.mean_return(starts)
    refined = fine.mean_return(starts)
    change = abs(refined - optimum)
    exact = change < EXACT_TOLERANCE * abs(optimum - float(reference_return))
    grid = "x".join(str(n) for n in coarse.points)
    label = "exact" if exact else f"DP on a {grid}-point grid, within {change:.3g}"
    return Refinement(
        exact=bool(exact),
        points=coarse.points,
        change=change,
        label=label,
        optimum=optimum,
        refined=refined,
        solution=coarse,
    )
