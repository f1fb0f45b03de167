"""Gymnasium ids of the plants, registered without importing torch or the plants.

``import rl4eng`` registers the built-in plants' ids here (gymnasium is imported, nothing more);
a plant registered later (:func:`rl4eng.plants.register_plant`) registers its own. The env itself,
:class:`rl4eng.gymnasium_env.EngineeringGymEnv`, loads at the first ``gymnasium.make``.
"""

from __future__ import annotations

import gymnasium

__all__ = ["GYM_IDS", "register_gym_id"]

#: Gymnasium id -> rl4eng plant name.
GYM_IDS: dict[str, str] = {}


def register_gym_id(env_id: str, plant: str) -> None:
    """Register ``env_id`` with Gymnasium for the plant named ``plant`` (idempotent)."""
    GYM_IDS[env_id] = plant
    if env_id in gymnasium.registry:
        return
    gymnasium.register(
        id=env_id,
        entry_point="rl4eng.gymnasium_env:EngineeringGymEnv",
        kwargs={"plant": plant},
        # No TimeLimit wrapper: the env truncates at its own ``max_steps`` (a parameter).
        max_episode_steps=None,
    )
