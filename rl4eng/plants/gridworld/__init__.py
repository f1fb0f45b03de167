"""The chapter's 4x4 grid world: reach the goal, avoid the pit (tabular Q-learning's home).

=================  ==========================================================================
``env.py``         the moves (``gridworld_dynamics``) and the batched env ``GridWorldEnv``
``optimal.py``     the optimum by backward induction over the steps left
``figures.py``     every policy's greedy action in each cell
=================  ==========================================================================
"""

from __future__ import annotations

import numpy as np

from rl4eng.plants.gridworld.env import MOVES, GridWorldEnv, gridworld_dynamics
from rl4eng.plants.gridworld.figures import gridworld_action_grid, plot_gridworld_policies
from rl4eng.plants.gridworld.optimal import GridWorldOptimal
from rl4eng.plants.plant import Metric, Plant, QualityTarget
from rl4eng.plants.registry import register_plant
from rl4eng.random_policy import RandomPolicy

__all__ = [
    "MOVES",
    "GridWorldEnv",
    "GridWorldOptimal",
    "GridWorldPlant",
    "gridworld_action_grid",
    "gridworld_dynamics",
]


@register_plant
class GridWorldPlant(Plant):
    """The grid world's declaration: the random baseline, the optimum, success rates."""

    name = "gridworld"
    env_cls = GridWorldEnv
    title = "grid world"
    reference = "random"
    reference_text = "`random`"
    metrics = (
        Metric("success", "success", "{:.0%}", report=True),
        Metric("pit", "pit", "{:.0%}"),
        Metric("steps", "steps", "{:.1f}"),
    )
    gym_id = "rl4eng/GridWorld-v0"
    quality_targets = tuple(
        QualityTarget(algo, metric, 1.0)
        for algo in ("ppo", "dqn", "qlearning")
        for metric in ("score", "success")
    )
    order = 2

    def baseline_factories(self, env, *, tune_seed, tuned_on=None):
        """``random`` (seed 0); nothing is tuned."""
        return {"random": lambda: RandomPolicy(env, seed=0)}

    def optimum(self, env):
        return GridWorldOptimal(env)

    def plot_trajectories(self, env, trajectories, alive, out_dir, *, policies):
        # The policies' actions in every cell say more than one path.
        return [plot_gridworld_policies(env, policies, out_dir / "policies.png")]

    def plot_policy_view(self, env, policies, out_dir):
        """Each policy's greedy action in every cell (Q-learning's greedy table), beside the optimum's."""
        return [plot_gridworld_policies(env, policies, out_dir / "policy_view.png")]

    def observation_bounds(self, env):
        n = int(env.observation_spec["observation"].shape[-1])  # one-hot cells
        return np.zeros(n, np.float32), np.ones(n, np.float32)
