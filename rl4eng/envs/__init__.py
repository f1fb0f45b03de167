"""The engineering plants as batched TorchRL environments, and the registry that names them.

Adding an environment: write ``rl4eng/envs/<name>.py`` with an :class:`EngineeringEnv` subclass,
add one line to :data:`ENVS`, one yaml in ``conf/env/``, and its baselines and optimum to
``rl4eng.baselines.BASELINES`` and ``rl4eng.optimal.OPTIMA``.
"""

from __future__ import annotations

from rl4eng.envs.base import EngineeringEnv
from rl4eng.envs.battery import BatteryEnv
from rl4eng.envs.gridworld import GridWorldEnv
from rl4eng.envs.tank import TankLevelEnv

__all__ = ["ENVS", "BatteryEnv", "EngineeringEnv", "GridWorldEnv", "TankLevelEnv", "make_env"]

#: registry: name used in configs and on the command line -> env class.
ENVS: dict[str, type[EngineeringEnv]] = {
    "gridworld": GridWorldEnv,
    "tank": TankLevelEnv,
    "battery": BatteryEnv,
}


def make_env(name: str, **params) -> EngineeringEnv:
    """Build the env registered as ``name`` with keyword ``params`` (``batch_size``, ``seed``, ...)."""
    try:
        cls = ENVS[name]
    except KeyError:
        raise ValueError(f"unknown env {name!r}: choose one of {sorted(ENVS)}") from None
    return cls(**params)
