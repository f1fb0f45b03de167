"""The tank over a range of conditions: trained on a distribution of plants, judged on held-out ones.

``env=tank_varying`` is the chapter's tank with its training distribution switched on (see
:mod:`rl4eng.plants.tank_varying.env`): every episode is another plant (setpoint, outlet
coefficient, area, sensor noise, inflow disturbance, maybe a setpoint step), and the controller
observes what a real one would: the measurement, the setpoint and a short history of
measurements and inflows. Everything else is the tank's (``rl4eng/plants/tank/``): the physics,
the PID, the tuner (here over the distribution, on noisy rollouts), the DP optimum (here per
drawn plant: an oracle) and the figure; this plant adds the offset-free MPC on the nominal model
(``rl4eng/plants/tank/mpc.py``) to the baselines.

The held-out test is a condition grid (``python -m rl4eng.evaluate checkpoint=RUN
conditions=tank_grid``): fixed plants, inside and outside the training ranges.
"""

from __future__ import annotations

from rl4eng.plants.registry import register_plant
from rl4eng.plants.tank import TankPlant
from rl4eng.plants.tank.baselines import chapter_pid
from rl4eng.plants.tank.mpc import tuned_mpc
from rl4eng.plants.tank.tuning import tuned_pid
from rl4eng.plants.tank_varying import models  # noqa: F401  (registers its actor)
from rl4eng.plants.tank_varying.env import TRAINING_DISTRIBUTION, TankVaryingEnv
from rl4eng.random_policy import RandomPolicy

__all__ = ["TRAINING_DISTRIBUTION", "TankVaryingEnv", "TankVaryingPlant"]


@register_plant
class TankVaryingPlant(TankPlant):
    """The varying tank's declaration: the tank's, with the MPC and tuning over the distribution."""

    name = "tank_varying"
    env_cls = TankVaryingEnv
    title = "tank over a range of conditions"
    tuned_baselines = ("pid_tuned", "mpc", "mpc_nominal")
    gym_id = "rl4eng/TankVarying-v0"
    # Its targets are on the condition grid: `python -m rl4eng.bench conditions`.
    quality_targets = ()
    #: a plant drawn per episode and the MPC baselines: issue 16's 60 s for one default command.
    command_budget_s = 60.0
    report_note = (
        "- **tank_varying**: every evaluation start is another plant drawn from the training "
        "distribution; `optimal` is an oracle there (it knows the drawn plant and reads the true "
        "level). `pid_tuned` and `mpc` are tuned over the same distribution, on training draws."
    )
    order = 1

    def baseline_factories(self, env, *, tune_seed, tuned_on=None):
        """``pid``; ``pid_tuned`` and ``mpc``/``mpc_nominal`` tuned over ``tuned_on`` (the
        training distribution; default ``env``) on noisy training draws; ``random``."""
        return {
            "pid": lambda: chapter_pid(env),
            "pid_tuned": lambda: tuned_pid(env, tune_seed=tune_seed, tuned_on=tuned_on),
            "mpc": lambda: tuned_mpc(env, tune_seed=tune_seed, tuned_on=tuned_on),
            "mpc_nominal": lambda: tuned_mpc(
                env, tune_seed=tune_seed, tuned_on=tuned_on, offset_free=False
            ),
            "random": lambda: RandomPolicy(env, seed=0),
        }
