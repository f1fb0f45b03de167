"""The engineering plants: one folder each, with its env, baselines, optimum and figure.

==================  =====================================================================
``tank/``           level control of a tank with an outlet (the chapter's PID comparison)
``tank_varying/``   the tank over a range of conditions (trained on a distribution of plants)
``battery/``        battery arbitrage against one day's price curve (the chapter's rules)
``battery_market/`` the same battery on real day-ahead prices, judged on an unseen year
``gridworld/``      the chapter's 4x4 grid world (tabular Q-learning)
``physics.py``      a plant declared from its physics (:class:`PhysicsPlant`): env, baselines, optimum
==================  =====================================================================

Each folder's ``__init__.py`` holds the plant's :class:`~rl4eng.plants.plant.Plant` declaration
and registers it; :mod:`rl4eng.plants.env` is the batched TorchRL env they all build on. Plants
from outside the package register themselves with :func:`register_plant` (see
:mod:`rl4eng.plants.registry`).
"""

from __future__ import annotations

# The built-in plants register themselves when imported.
from rl4eng.plants.battery import BatteryEnv, BatteryPlant  # noqa: E402
from rl4eng.plants.battery_market import BatteryMarketEnv, BatteryMarketPlant  # noqa: E402
from rl4eng.plants.env import EngineeringEnv
from rl4eng.plants.gridworld import GridWorldEnv, GridWorldPlant  # noqa: E402
from rl4eng.plants.physics import Param, PhysicsEnv, PhysicsPlant
from rl4eng.plants.plant import Metric, Plant, QualityTarget
from rl4eng.plants.registry import (
    PLANTS,
    build_env,
    evaluation_envs,
    get_plant,
    load_plugins,
    make_env,
    plant_of,
    register_plant,
)
from rl4eng.plants.tank import TankLevelEnv, TankPlant  # noqa: E402
from rl4eng.plants.tank_varying import TankVaryingEnv, TankVaryingPlant  # noqa: E402

load_plugins()

__all__ = [
    "PLANTS",
    "BatteryEnv",
    "BatteryMarketEnv",
    "BatteryMarketPlant",
    "BatteryPlant",
    "EngineeringEnv",
    "GridWorldEnv",
    "GridWorldPlant",
    "Metric",
    "Param",
    "PhysicsEnv",
    "PhysicsPlant",
    "Plant",
    "QualityTarget",
    "TankLevelEnv",
    "TankPlant",
    "TankVaryingEnv",
    "TankVaryingPlant",
    "build_env",
    "evaluation_envs",
    "get_plant",
    "load_plugins",
    "make_env",
    "plant_of",
    "register_plant",
]
