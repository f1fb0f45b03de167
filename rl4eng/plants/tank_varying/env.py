"""The tank with its training distribution on: a different plant every episode.

:class:`TankVaryingEnv` is :class:`~rl4eng.plants.tank.env.TankLevelEnv` under its own name with
other defaults (:data:`TRAINING_DISTRIBUTION`): per episode, the setpoint, the outlet coefficient,
the area, the measurement noise std and the inflow disturbance std are drawn uniformly, a share
of the episodes has a setpoint step, and the observation holds a short history of measurements
and inflows, from which a controller can infer the plant. Every bound is an override
(``env.setpoint_range=[2,8]``); ``env.<name>_range=null`` fixes that quantity at ``env.<name>``.
"""

from __future__ import annotations

import inspect
import typing
from typing import Any

from rl4eng.plants.tank.env import TankLevelEnv

__all__ = ["TRAINING_DISTRIBUTION", "TankVaryingEnv"]

#: the defaults that make the chapter's tank a distribution of tanks.
TRAINING_DISTRIBUTION: dict[str, Any] = {
    "setpoint_range": (2.0, 8.0),
    "outlet_coefficient_range": (0.35, 0.65),
    "area_range": (0.7, 1.5),
    "measurement_noise_std_range": (0.0, 0.15),
    "inflow_disturbance_std_range": (0.0, 0.15),
    "setpoint_step_share": 0.3,
    "setpoint_step_window": (20, 80),
    "history_length": 4,
}


class TankVaryingEnv(TankLevelEnv):
    """The tank over a range of conditions (``env=tank_varying``; see the module docstring).

    Takes :class:`TankLevelEnv`'s keyword arguments, with :data:`TRAINING_DISTRIBUTION` as the
    defaults of the ones it names.
    """

    name = "tank_varying"
    parameters = {
        name: param.replace(default=TRAINING_DISTRIBUTION[name])
        if name in TRAINING_DISTRIBUTION
        else param
        for name, param in TankLevelEnv.parameters.items()
    }

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**{**TRAINING_DISTRIBUTION, **kwargs})


def _signature_with_defaults(function, defaults: dict[str, Any]) -> inspect.Signature:
    signature = inspect.signature(function)
    return signature.replace(
        parameters=[
            p.replace(default=defaults[p.name]) if p.name in defaults else p
            for p in signature.parameters.values()
        ]
    )


# The config schema (rl4eng.config.env_schema) and help() read the signature: the tank's, with the
# training distribution's defaults, so that each default is written once.
TankVaryingEnv.__init__.__signature__ = _signature_with_defaults(
    TankLevelEnv.__init__, TRAINING_DISTRIBUTION
)
TankVaryingEnv.__init__.__annotations__ = typing.get_type_hints(TankLevelEnv.__init__)
