"""The optimum of every plant, by dynamic programming on the env's own dynamics and reward.

Each optimum is a :class:`~rl4eng.policy.FixedPolicy` that maximises the undiscounted episode
return of its env, so every other controller can be scored as a fraction of what is physically
possible. It is an *oracle*: it reads the true physical state the env writes (``level``,
``charge``, ``position``, with ``setpoint``, ``hour`` and ``step_count``), never the
``observation`` vector, which may be noisy or a feature encoding.

Besides :meth:`act`, each optimum has ``optimal_return(tensordict)``: the optimal return-to-go
(float64, shape ``batch``) of the states in a tensordict, e.g. the reset tensordict of an
evaluation batch.

=============  ===================  ======================================================
env            optimum              method (exactness)
=============  ===================  ======================================================
``gridworld``  GridWorldOptimal     backward induction over the steps left (exact)
``battery``    BatteryOptimal       DP on the finite set of reachable charges (exact)
``tank``       TankOptimal          DP on a fine level grid, one-step lookahead (< 0.1 %)
=============  ===================  ======================================================
"""

from __future__ import annotations

from typing import Any

from rl4eng.optimal.battery import BatteryOptimal
from rl4eng.optimal.gridworld import GridWorldOptimal
from rl4eng.optimal.tank import TankOptimal
from rl4eng.policy import FixedPolicy

__all__ = ["OPTIMA", "BatteryOptimal", "GridWorldOptimal", "TankOptimal", "make_optimal"]

#: registry: env name -> the class that computes its optimum from an env instance.
OPTIMA: dict[str, type[FixedPolicy]] = {
    "gridworld": GridWorldOptimal,
    "tank": TankOptimal,
    "battery": BatteryOptimal,
}


def make_optimal(env: Any, **options: Any) -> FixedPolicy:
    """The optimal policy of ``env`` (solved now, or lazily for the battery).

    Args:
        env: an rl4eng env instance of any batch size; its ``name`` picks the optimum.
        **options: keyword options of that optimum (e.g. ``n_levels`` for the tank).

    Returns:
        The optimum, a :class:`~rl4eng.policy.FixedPolicy` with ``optimal_return(tensordict)``.

    Raises:
        ValueError: if no optimum is registered for ``env.name``, or the optimum does not cover
            the env's configuration (e.g. a stochastic tank).
    """
    name = getattr(env, "name", None)
    try:
        cls = OPTIMA[name]
    except KeyError:
        raise ValueError(
            f"no optimum for env {name!r}: choose an env among {sorted(OPTIMA)} "
            "or register its optimum in rl4eng.optimal.OPTIMA"
        ) from None
    return cls(env, **options)
