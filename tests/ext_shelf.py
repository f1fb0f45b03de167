"""A plugin plant whose author documents ``__init__`` and ships its own configs: a shelf carriage.

The carriage of ``ext_plant.py`` on a shorter rail. Its parameters are documented in the
``Args:`` section of ``__init__``'s docstring (not the class's), and its tuned PPO settings live in
``ext_shelf_conf/env_algo/shelf_ppo.yaml``, declared by ``config_dir``: no ``hydra.searchpath``.
"""

from __future__ import annotations

from pathlib import Path

from ext_plant import CarriageEnv, CarriagePlant

from rl4eng.plants import register_plant


class ShelfEnv(CarriageEnv):
    """A carriage on a shelf rail, driven to a slot (batched, seeded)."""

    name = "shelf"

    def __init__(
        self,
        *,
        n_slots: int = 9,
        target: int = 4,
        move_cost: float = 0.2,
        max_steps: int = 16,
        **kwargs,
    ) -> None:
        """Build the shelf.

        Args:
            n_slots: positions on the shelf rail (> 0).
            target: the slot the carriage must hold, in ``[0, n_slots - 1]``.
            move_cost: the cost of one move, beside the distance to the target (>= 0).
            max_steps: episode length in steps (> 0).
        """
        super().__init__(
            n_slots=n_slots, target=target, move_cost=move_cost, max_steps=max_steps, **kwargs
        )


@register_plant
class ShelfPlant(CarriagePlant):
    """The shelf's declaration: the carriage's, with its own env and configs."""

    name = "shelf"
    env_cls = ShelfEnv
    title = "shelf"
    gym_id = None
    config_dir = Path(__file__).parent / "ext_shelf_conf"
