"""The exact optimum of the grid world: finite-horizon backward induction over the steps left.

The grid world is deterministic and its episodes are capped at ``env.max_steps`` steps, so the
optimal undiscounted return-to-go depends on the cell *and* on the number of steps left. With
``V_0 = 0`` and, for ``k = 1, ..., max_steps``::

    Q_k(s, a) = r(s') + (0 if s' is the goal or the pit else V_{k-1}(s')),   s' = move(s, a)
    V_k(s)    = max_a Q_k(s, a)                     (V_k = 0 on the goal and the pit)

which is exact (no discounting, no approximation): from the chapter's start (0, 0) the optimum is
``5 * (-0.1) + 10 = 9.5`` in 6 steps. The moves and the rewards come from the env itself
(:func:`~rl4eng.plants.gridworld.env.gridworld_dynamics` and :meth:`GridWorldEnv.outcome`), so the table
solves exactly the plant that the agents face.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from rl4eng.plants.gridworld.env import MOVES, GridWorldEnv, gridworld_dynamics
from rl4eng.policy import FixedPolicy

__all__ = ["GridWorldOptimal"]

#: actions whose Q-value lies within this of the best count as tied (ties go to the lowest index).
TIE_TOLERANCE = 1e-12


class GridWorldOptimal(FixedPolicy):
    """Optimal grid-world policy: an oracle on the true cell and the steps left.

    Reads ``position`` (``(x, y)``) and ``step_count``; writes the action (int64, shape
    ``batch``). Among optimal actions it takes the lowest index (0 up, 1 right, 2 down, 3 left),
    so from (0, 0) it goes up first. On the goal, the pit, or with no steps left, it returns 0
    (nothing it does matters there).

    Args:
        env: a :class:`~rl4eng.plants.gridworld.env.GridWorldEnv` of any batch size (only its rules are
            used).

    Raises:
        ValueError: if ``env`` is not a grid world.
    """

    def __init__(self, env: GridWorldEnv) -> None:
        if getattr(env, "name", None) != "gridworld":
            raise ValueError(
                f"GridWorldOptimal needs a gridworld env, got {getattr(env, 'name', env)!r}: "
                "use rl4eng.plants.plant_of(env).optimum(env) to pick the right optimum"
            )
        super().__init__(in_keys=["position", "step_count"])
        self.size = int(env.size)
        self.max_steps = int(env.max_steps)
        device = env.device
        n_cells = self.size * self.size
        n_actions = len(MOVES)

        # Every cell (x, y) in the env's indexing y * size + x.
        index = torch.arange(n_cells, device=device)
        cells = torch.stack([index % self.size, index // self.size], dim=-1)
        actions = torch.arange(n_actions, device=device).expand(n_cells, n_actions)
        arrival = gridworld_dynamics(
            cells.unsqueeze(1).expand(n_cells, n_actions, 2), actions, self.size
        )
        reward, ends = env.outcome(arrival)
        reward = reward.to(torch.float64)
        next_cell = env.cell_index(arrival)
        _, absorbing = env.outcome(cells)

        # value[k, s]: optimal return with k steps left; best[k, s]: the action that achieves it.
        value = torch.zeros(self.max_steps + 1, n_cells, dtype=torch.float64, device=device)
        best = torch.zeros(self.max_steps + 1, n_cells, dtype=torch.int64, device=device)
        for k in range(1, self.max_steps + 1):
            q = reward + torch.where(ends, 0.0, value[k - 1][next_cell])
            v = q.amax(dim=-1)
            # argmax returns the first maximum: with the tolerance this is the lowest tied index.
            best[k] = (q >= v.unsqueeze(-1) - TIE_TOLERANCE).to(torch.int8).argmax(dim=-1)
            value[k] = torch.where(absorbing, 0.0, v)
            best[k] = torch.where(absorbing, 0, best[k])
        self.register_buffer("value_table", value)
        self.register_buffer("action_table", best)

    def _steps_left_and_cell(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        position = tensordict.get("position").reshape(-1, 2)
        step_count = tensordict.get("step_count").reshape(-1)
        steps_left = (self.max_steps - step_count).clamp(0, self.max_steps)
        cell = position[:, 1] * self.size + position[:, 0]
        return steps_left, cell

    def act(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Optimal action (int64, shape ``batch``) of every plant in ``tensordict``."""
        steps_left, cell = self._steps_left_and_cell(tensordict)
        return self.action_table[steps_left, cell].reshape(tensordict.batch_size)

    def optimal_return(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Optimal undiscounted return-to-go (float64, shape ``batch``) of the states in ``tensordict``."""
        steps_left, cell = self._steps_left_and_cell(tensordict)
        return self.value_table[steps_left, cell].reshape(tensordict.batch_size)
