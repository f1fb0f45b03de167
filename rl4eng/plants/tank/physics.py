"""The tank's physics, in one place: one explicit-Euler step of ``dh/dt = (F_in - k sqrt(h)) / A``.

A leaf module, so that the env, the estimator, the tuner, the MPC and the dynamic programme all
call the same function without importing each other.
"""

from __future__ import annotations

import torch

__all__ = ["tank_dynamics"]


def tank_dynamics(
    level: torch.Tensor,
    inflow: torch.Tensor,
    *,
    area: float | torch.Tensor,
    outlet_coefficient: float | torch.Tensor,
    dt: float,
    level_max: float,
) -> torch.Tensor:
    """One explicit-Euler step of the tank: the level (m) after ``dt`` seconds at ``inflow`` (m^3/s).

    This is the only copy of the physics: the env, the estimator, the PID tuner, the MPC and the
    dynamic programme call it.
    """
    outflow = outlet_coefficient * torch.sqrt(level.clamp(min=0.0))
    return (level + (inflow - outflow) / area * dt).clamp(0.0, level_max)
