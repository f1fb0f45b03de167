"""The tank: keep the level at a setpoint with the inlet flow (the chapter's PID comparison).

=================  ==========================================================================
``physics.py``     the physics (``tank_dynamics``), the one copy everything below calls
``env.py``         the batched env ``TankLevelEnv``
``estimator.py``   the Kalman filter of level and extra inflow (the MPC's; the env's observer)
``baselines.py``   the PID control law; the chapter's PID
``tuning.py``      the anti-windup PID's gains, tuned on training starts
``optimal.py``     the optimum by dynamic programming over a fine level grid
``mpc.py``         offset-free model-predictive control on the nominal model (Kalman + DP)
``figures.py``     level and inflow of every policy from one start
``figures.py``     level and inflow of every policy from one start; the inflow over level
=================  ==========================================================================
"""

from __future__ import annotations

import numpy as np

from rl4eng.plants.plant import Metric, Plant, QualityTarget
from rl4eng.plants.registry import register_plant
from rl4eng.plants.tank.baselines import PIDPolicy, chapter_pid
from rl4eng.plants.tank.env import TankLevelEnv, steady_state_inflow, tank_dynamics
from rl4eng.plants.tank.figures import (
    plot_tank_conditions,
    plot_tank_policy_view,
    plot_tank_trajectories,
)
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

    def baseline_factories(self, env, *, tune_seed, tuned_on=None):
        """``pid`` (the chapter's), ``pid_tuned`` (anti-windup, tuned) and ``random`` (seed 0)."""
        return {
            "pid": lambda: chapter_pid(env),
            "pid_tuned": lambda: tuned_pid(env, tune_seed=tune_seed, tuned_on=tuned_on),
            "random": lambda: RandomPolicy(env, seed=0),
        }

    def optimum(self, env):
        """The DP optimum (stochastic DP with an inflow disturbance); with measurement noise or
        drawn plants, the DP reading the true level (and the plant): an oracle (``optimum_note``).
        """
        return TankOptimal(env, oracle=True)

    def optimum_is_exact(self, env):
        return not env.measurement_noisy and not env.varies

    def optimum_label(self, env):
        if env.varies:
            return "optimal (oracle: reads the true level and the plant)"
        if env.measurement_noisy:
            return "optimal (oracle: reads the true level)"
        return "optimal"

    def optimum_note(self, env):
        if env.varies:
            return (
                "**`optimal` is an oracle** (reads the true level and the plant): the DP of each "
                "drawn plant, knowing its outlet coefficient, area, disturbance and setpoint step, "
                "and reading its true level through any measurement noise; a bound on what a "
                "controller of the measurement can do, not a controller. Scores are against this "
                "bound."
            )
        if env.measurement_noisy:
            return (
                "**The plant is stochastic (measurement noise)**: no exact optimum is computed; "
                "`optimal` is an oracle (reads the true level): the DP of the plant"
                + (" (the inflow disturbance by quadrature)" if env.disturbed else "")
                + " reading its true level, a bound on what a controller of the measurement can "
                "do. Scores are against this bound."
            )
        if len(set(env.setpoint_schedule.tolist())) > 1:
            return (
                "**The setpoint steps**: `optimal` knows the schedule in advance (the exact "
                "optimum of the plant with its schedule), a preview that controllers of the "
                "current setpoint do not have."
            )
        return None

    def plot_trajectories(self, env, trajectories, alive, out_dir, *, policies):
        return [plot_tank_trajectories(env, trajectories, alive, out_dir / "trajectories.png")]

    def plot_policy_view(self, env, policies, out_dir):
        """The inflow over level (and setpoint, where it varies) of each policy."""
        path = out_dir / "policy_view.png"
        return [plot_tank_policy_view(env, policies, path, optimum=self.optimum)]

    def plot_conditions(self, envs, trajectories, alive, path, *, lead):
        """The lead policy (the agent), ``pid_tuned`` and ``mpc`` against the setpoint."""
        drawn = list(dict.fromkeys([lead, "pid_tuned", "mpc"]))
        return [plot_tank_conditions(envs, trajectories, alive, path, policies=drawn)]

    def observation_bounds(self, env):
        # [measured level, measured - setpoint, setpoint]: the env clips the (measured) level to
        # [0, level_max] and every setpoint lies in (0, level_max]; then the changes of the
        # measurement since the earlier ones, in [-level_max, level_max], and the commanded
        # inflows, in [0, max_inflow].
        if env.oracle_observation or env.observer:
            return None  # the hidden parameters, the estimated extra inflow: no natural bound
        top, h = env.level_max, env.history_length
        low = [0.0, -top, 0.0] + [-top] * h + [0.0] * h
        high = [top, top, top] + [top] * h + [env.max_inflow] * h
        return np.array(low, np.float32), np.array(high, np.float32)
