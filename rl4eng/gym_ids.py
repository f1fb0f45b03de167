"""Gymnasium ids of the plants, registered without importing torch or the plants.

A plant's id is its declaration's ``gym_id`` (:class:`rl4eng.plants.Plant`), and nothing else.
``import rl4eng`` registers the built-in plants' ids (gymnasium is imported, nothing more): it
reads each ``rl4eng/plants/<name>/__init__.py``'s declaration as source (:func:`declared_gym_ids`)
rather than importing it, which would load torch. A plant registered later
(:func:`rl4eng.plants.register_plant`) registers its own. The env itself,
:class:`rl4eng.gymnasium_env.EngineeringGymEnv`, loads at the first ``gymnasium.make``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import gymnasium

__all__ = ["GYM_IDS", "declared_gym_ids", "register_gym_id"]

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


def _constant(body: list[ast.stmt], attribute: str) -> str | None:
    for statement in body:
        targets = (
            statement.targets
            if isinstance(statement, ast.Assign)
            else [statement.target]
            if isinstance(statement, ast.AnnAssign)
            else []
        )
        for target in targets:
            if isinstance(target, ast.Name) and target.id == attribute:
                value = statement.value
                if isinstance(value, ast.Constant) and isinstance(value.value, str):
                    return value.value
    return None


def declared_gym_ids(plants_dir: Path | None = None) -> dict[str, str]:
    """Gymnasium id -> plant name, as the built-in plants' declarations set ``gym_id``.

    Each ``plants/<folder>/__init__.py`` is parsed (never run): every class there that sets
    ``name`` and ``gym_id`` to strings is a declaration.
    """
    folder = plants_dir or Path(__file__).resolve().parent / "plants"
    ids: dict[str, str] = {}
    for init in sorted(folder.glob("*/__init__.py")):
        tree = ast.parse(init.read_text(), filename=str(init))
        for node in tree.body:
            if isinstance(node, ast.ClassDef):
                name, gym_id = _constant(node.body, "name"), _constant(node.body, "gym_id")
                if name and gym_id:
                    ids[gym_id] = name
    return ids
