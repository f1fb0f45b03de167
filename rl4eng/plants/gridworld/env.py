"""The chapter's warm-up grid world: walk from the start to the goal without falling in the pit.

A 4x4 grid in the chapter's coordinates ``(x, y)``: the agent starts at (0, 0); reaching the goal
(3, 3) pays +10 and ends the episode, stepping into the pit (1, 1) pays -10 and ends it, every
other step costs -0.1. Actions 0 up (y+1), 1 right (x+1), 2 down (y-1), 3 left (x-1); a move into
a wall leaves the agent where it is.

The chapter's episodes end only at the goal or the pit. We add a step cap (``max_steps``, 100 by
default) after which the episode is *truncated*, so that a policy that walks into a wall forever
still finishes; the optimal path takes 6 steps, so the cap never binds for a sensible policy.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torchrl.data import Categorical, Composite, Unbounded

from rl4eng.plants.env import EngineeringEnv
from rl4eng.plants.params import Param

__all__ = ["MOVES", "GridWorldEnv", "gridworld_dynamics"]

#: (dx, dy) of actions up, right, down, left.
MOVES = ((0, 1), (1, 0), (0, -1), (-1, 0))


def gridworld_dynamics(position: torch.Tensor, action: torch.Tensor, size: int) -> torch.Tensor:
    """Position ``(..., 2)`` after ``action`` (0 up, 1 right, 2 down, 3 left) on a ``size`` grid."""
    # index_select, not ``moves[action]``: the same rows, about 8x faster at 65536 plants.
    moves = _moves(position.dtype, position.device).index_select(0, action.reshape(-1))
    return (position + moves.reshape(position.shape)).clamp(0, size - 1)


_MOVES_CACHE: dict[tuple[torch.dtype, torch.device], torch.Tensor] = {}


def _moves(dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """:data:`MOVES` as a tensor, built once per dtype and device (not at every step)."""
    key = (dtype, device)
    moves = _MOVES_CACHE.get(key)
    if moves is None:
        moves = _MOVES_CACHE[key] = torch.tensor(MOVES, dtype=dtype, device=device)
    return moves


class GridWorldEnv(EngineeringEnv):
    """Batched grid world (see the module docstring for the rules).

    Keys: ``observation`` = one-hot of the cell (``size * size``); ``state`` = cell index
    ``y * size + x``; ``position`` = ``(x, y)``; ``step_count``.

    The keyword arguments, with their allowed ranges, are :attr:`parameters` (the ``Args:``
    below is made from it); the defaults are the signature's.
    """

    name = "gridworld"
    plant_state_keys = ("position",)
    parameters = {
        "size": Param(doc="side of the square grid", low=2),
        "start": Param(doc="start cell ``(x, y)``, each in ``[0, size)``"),
        "goal": Param(doc="goal cell ``(x, y)``; reaching it ends the episode"),
        "pit": Param(doc="pit cell ``(x, y)``; stepping in ends the episode"),
        "goal_reward": Param(doc="reward for reaching the goal"),
        "pit_reward": Param(doc="reward for falling in the pit"),
        "step_reward": Param(doc="reward of every other step"),
        "max_steps": Param(doc="step cap after which the episode is truncated", gt=0),
    }
    stochastic = False

    def __init__(
        self,
        *,
        size: int = 4,
        start: Sequence[int] = (0, 0),
        goal: Sequence[int] = (3, 3),
        pit: Sequence[int] = (1, 1),
        goal_reward: float = 10.0,
        pit_reward: float = -10.0,
        step_reward: float = -0.1,
        max_steps: int = 100,
        **kwargs,
    ) -> None:
        params = {k: v for k, v in locals().items() if k not in ("self", "kwargs", "__class__")}
        self.check_parameters(params)
        # Rules between parameters (each one alone is checked by the table).
        cells = {}
        for label, cell in (("start", start), ("goal", goal), ("pit", pit)):
            cell = tuple(int(c) for c in cell)
            if len(cell) != 2 or not all(0 <= c < size for c in cell):
                raise ValueError(
                    f"{label}={list(cell)!r} is invalid: give [x, y] with 0 <= x, y < size={size}"
                )
            cells[label] = cell
        if len(set(cells.values())) != 3:
            raise ValueError("start, goal and pit must be three different cells")
        self.size = int(size)
        self.start, self.goal, self.pit = cells["start"], cells["goal"], cells["pit"]
        self.goal_reward = float(goal_reward)
        self.pit_reward = float(pit_reward)
        self.step_reward = float(step_reward)
        self.max_steps = int(max_steps)
        super().__init__(params=params, **kwargs)
        self.position = torch.zeros((*self.batch_size, 2), dtype=torch.int64, device=self.device)
        self._start = torch.tensor(self.start, device=self.device)
        self._goal_cell = self.goal[1] * self.size + self.goal[0]
        self._pit_cell = self.pit[1] * self.size + self.pit[0]
        self._eye = torch.eye(self.size * self.size, device=self.device)

    def _make_specs(self) -> None:
        b = self.batch_size
        n = self.size * self.size
        self.observation_spec = Composite(
            observation=Unbounded((*b, n), device=self.device),
            state=Categorical(n, shape=b, device=self.device),
            position=Unbounded((*b, 2), dtype=torch.int64, device=self.device),
            step_count=Unbounded((*b, 1), dtype=torch.int64, device=self.device),
            shape=b,
            device=self.device,
        )
        self.action_spec = Categorical(4, shape=b, device=self.device)
        self.reward_spec = Unbounded((*b, 1), device=self.device)

    def cell_index(self, position: torch.Tensor) -> torch.Tensor:
        """Cell index ``y * size + x`` of positions ``(..., 2)``."""
        return position[..., 1] * self.size + position[..., 0]

    def outcome(self, position: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(reward, terminated)`` of arriving at ``position``."""
        cell = self.cell_index(position)
        at_goal, at_pit = cell == self._goal_cell, cell == self._pit_cell
        reward = torch.full(position.shape[:-1], self.step_reward, device=self.device)
        reward = torch.where(
            at_goal, self.goal_reward, torch.where(at_pit, self.pit_reward, reward)
        )
        return reward, at_goal | at_pit

    def _placed(self, names: set[str]) -> None:
        if "position" in names and bool(((self.position < 0) | (self.position >= self.size)).any()):
            raise ValueError(
                f"position={self.position[0].tolist()} is off the grid: x and y must lie in "
                f"[0, {self.size - 1}]"
            )

    def _init_state(self, mask: torch.Tensor | None) -> None:
        start = self._start.expand_as(self.position)
        if mask is None:
            self.position = start.clone()
        else:
            self.position = torch.where(mask.unsqueeze(-1), start, self.position)

    def _advance(self, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        action = self._check_discrete_action(action.reshape(self.batch_size), len(MOVES))
        self.position = gridworld_dynamics(self.position, action, self.size)
        return self.outcome(self.position)

    def _observe(self) -> dict[str, torch.Tensor]:
        cell = self.cell_index(self.position)
        return {
            "observation": self._eye.index_select(0, cell.reshape(-1)).reshape(*cell.shape, -1),
            "state": cell,
            "position": self.position.clone(),
            "step_count": self.step_count.unsqueeze(-1).clone(),
        }

    def episode_metrics(self, trajectory, alive):
        """Grid world metrics per episode: success (goal reached), pit, steps taken."""
        reward = trajectory["next", "reward"][..., 0]
        terminated = trajectory["next", "terminated"][..., 0] & alive
        at_goal = terminated & (reward == self.goal_reward)
        at_pit = terminated & (reward == self.pit_reward)
        return {
            "success": at_goal.any(-1).float(),
            "pit": at_pit.any(-1).float(),
            "steps": alive.sum(-1).float(),
        }
