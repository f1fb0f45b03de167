"""The tank: keep the level at a setpoint with the inlet flow (the chapter's PID comparison).

=================  ==========================================================================
``env.py``         the physics (``tank_dynamics``) and the batched env ``TankLevelEnv``
``baselines.py``   the PID control law; the chapter's PID
``tuning.py``      the anti-windup PID's gains, tuned on training starts
``optimal.py``     the optimum by dynamic programming over a fine level grid
``figures.py``     level and inflow of every policy from one start; the inflow over level
=================  ==========================================================================
"""

from __future__ import annotations

import numpy as np

from rl4eng.plants.plant import Metric, Plant, QualityTarget
from rl4eng.plants.registry import register_plant
from rl4eng.plants.tank.baselines import PIDPolicy, chapter_pid
from rl4eng.plants.tank.env import TankLevelEnv, steady_state_inflow, tank_dynamics
from rl4eng.plants.tank.figures import plot_tank_policy_view, plot_tank_trajectories
from rl4eng.plants.tank.optimal import TankOptimal
from rl4eng.plants.tank.tuning import tuned_pid
from rl4eng.random_policy import RandomPolicy

__all__ = [
    "PIDPolicy",
    "TankLevelEnv",
    "TankOptimal",
    "TankPlant",
    "chapter_pid",
    "steady_state_inflow",
    "tank_dynamics",
    "tuned_pid",
]


@register_plant
class TankPlant(Plant):
    """The tank's declaration: PID baselines, the DP optimum, control metrics, its figure."""

    name = "tank"
    env_cls = TankLevelEnv
    title = "tank"
    reference = "pid"
    reference_text = "PID (`pid`)"
    metrics = (
        Metric("mse", "MSE (m²)", "{:.4f}", report=True),
        Metric("iae", "IAE (m·s)", "{:.2f}"),
        Metric("overshoot", "overshoot (m)", "{:.3f}"),
        Metric("settling_time", "settling (s)", "{:.1f}"),
        Metric("inflow_total_variation", "inflow TV (m³/s)", "{:.2f}"),
    )
    tuned_baselines = ("pid_tuned",)
    gym_id = "rl4eng/TankLevel-v0"
    quality_targets = (
        QualityTarget("ppo", "score", 0.995, action_mode="continuous"),
        QualityTarget("dqn", "score", 0.97, action_mode="discrete"),
        QualityTarget("qlearning", "score", 0.97, action_mode="discrete"),
    )
    report_note = (
        "- **tank**: dqn and qlearning need discrete actions and train on the 5 flow rates "
        "(`action_mode=discrete`), ppo on the continuous inflow; each has its own table, scored "
        "against the optimum of its own action space."
    )
    order = 0

    def baselines(self, env, *, tune_seed, tuned_on=None):
        """``pid`` (the chapter's), ``pid_tuned`` (anti-windup, tuned) and ``random`` (seed 0)."""
        return {
            "pid": chapter_pid(env),
            "pid_tuned": tuned_pid(env, tune_seed=tune_seed, tuned_on=tuned_on),
            "random": RandomPolicy(env, seed=0),
        }

    def optimum(self, env):
        """The DP optimum; for a noisy tank, that of the noise-free tank (see ``optimum_note``)."""
        if env.stochastic:
            nominal = {**env.params, "measurement_noise_std": 0.0, "inflow_disturbance_std": 0.0}
            env = TankLevelEnv(**nominal, batch_size=env.batch_size, device=env.device)
        return TankOptimal(env)

    def optimum_is_exact(self, env):
        return not env.stochastic

    def optimum_note(self, env):
        if not env.stochastic:
            return None
        return (
            "**The plant is stochastic**: `optimal` is the DP policy of the noise-free plant, run "
            "on the noisy one and reading the true state: a strong controller but not a bound; "
            "scores above 1 are possible."
        )

    def plot_trajectories(self, env, trajectories, alive, out_dir, *, policies):
        return [plot_tank_trajectories(env, trajectories, alive, out_dir / "trajectories.png")]

    def plot_policy_view(self, env, policies, out_dir):
        """The inflow over level (and setpoint, where it varies) of each policy."""
        path = out_dir / "policy_view.png"
        return [plot_tank_policy_view(env, policies, path, optimum=self.optimum)]

    def observation_bounds(self, env):
        # [measured level, measured - setpoint, setpoint]: the env clips the (measured) level to
        # [0, level_max] and every setpoint lies in (0, level_max].
        top = env.level_max
        return np.array([0.0, -top, 0.0], np.float32), np.array([top, top, top], np.float32)
