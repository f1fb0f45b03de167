"""The Kalman filter of an offset-free tank controller: the level and an unknown extra inflow.

On the nominal tank (outlet coefficient ``k0``, area ``A0``) with an *integrating disturbance*
``d``, an unknown extra inflow (m^3/s) that absorbs whatever the model gets wrong::

    h' = h + (F + d - k0 sqrt(h)) / A0 * dt,      d' = d,      y = h + v

an extended Kalman filter estimates ``(h, d)`` from the measured level ``y`` and the commanded
inflow ``F``: nothing else. A wrong outlet coefficient or area shows as a steady ``d``. One copy,
used by the MPC baseline (:class:`~rl4eng.plants.tank.mpc.TankMPC`) and by the tank's
``observer`` option, which adds the same estimate to what an agent observes (a real controller
can run this filter: it reads only measurements and its own actions).
"""

from __future__ import annotations

import torch

from rl4eng.plants.tank.physics import tank_dynamics

__all__ = [
    "NOMINAL_AREA",
    "NOMINAL_OUTLET_COEFFICIENT",
    "OBSERVER_COVARIANCES",
    "LevelDisturbanceFilter",
]

#: the nominal model of the MPC and the observer: the chapter's tank (m^2, m^2.5/s).
NOMINAL_AREA = 1.0
NOMINAL_OUTLET_COEFFICIENT = 0.5

#: the covariances of the env's ``observer``: the ones ``tune_mpc`` selects for the offset-free MPC
#: on the training draws of ``env=tank_varying`` (tune seed 12345): q_level (m^2), q_disturbance
#: ((m^3/s)^2), r_measurement (m^2) per step.
OBSERVER_COVARIANCES = {"q_level": 1e-2, "q_disturbance": 1e-3, "r_measurement": 3e-2}


class LevelDisturbanceFilter:
    """Extended Kalman filter on ``(level, disturbance)`` of the nominal tank (module docstring).

    The estimate is ``state = [level (m), disturbance (m^3/s)]`` with the covariance
    ``[P_hh, P_hd, P_dd]``, each of shape ``(*b, 2)`` and ``(*b, 3)``. The covariances may
    be floats or tensors of shape ``b`` (one filter per plant, for a tuner).

    Args:
        area: the model's area ``A0`` (m^2).
        outlet_coefficient: the model's outlet coefficient ``k0``.
        dt: the step (s).
        level_max: the tank's height (m); the level estimate is clipped to ``[0, level_max]``.
        q_level: process noise of the level per step (m^2).
        q_disturbance: process noise of the disturbance per step ((m^3/s)^2).
        r_measurement: measurement noise variance (m^2).
        initial_disturbance_var: the disturbance's variance at the start ((m^3/s)^2).
        offset_free: estimate the disturbance (``False``: ``d = 0`` always, the level alone).
    """

    def __init__(
        self,
        *,
        area: float,
        outlet_coefficient: float,
        dt: float,
        level_max: float,
        q_level: float | torch.Tensor,
        q_disturbance: float | torch.Tensor,
        r_measurement: float | torch.Tensor,
        initial_disturbance_var: float = 0.1,
        offset_free: bool = True,
    ) -> None:
        self.area = float(area)
        self.outlet_coefficient = float(outlet_coefficient)
        self.dt = float(dt)
        self.level_max = float(level_max)
        self.q_level, self.q_disturbance = q_level, q_disturbance
        self.r_measurement = r_measurement
        self.initial_disturbance_var = float(initial_disturbance_var)
        self.offset_free = bool(offset_free)

    def model_step(
        self, level: torch.Tensor, inflow: torch.Tensor, disturbance: torch.Tensor
    ) -> torch.Tensor:
        """The model's next level (m) at ``inflow + disturbance`` (m^3/s, clipped at 0)."""
        return tank_dynamics(
            level,
            (inflow + disturbance).clamp(min=0.0),
            area=self.area,
            outlet_coefficient=self.outlet_coefficient,
            dt=self.dt,
            level_max=self.level_max,
        )

    def initial(self, measurement: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The estimate at an episode start: the measurement, no disturbance."""
        state = torch.stack([measurement, torch.zeros_like(measurement)], dim=-1)
        d0 = self.initial_disturbance_var if self.offset_free else 0.0
        zero = torch.zeros_like(measurement)
        covariance = torch.stack([zero + self.r_measurement, zero, zero + d0], dim=-1)
        return state, covariance

    def update(
        self,
        measurement: torch.Tensor,
        state: torch.Tensor,
        covariance: torch.Tensor,
        inflow: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One step: predict from ``state`` and the ``inflow`` commanded since, correct with
        ``measurement`` (m, ``(b,)``). Returns the new ``(state, covariance)``."""
        level, disturbance = state[..., 0], state[..., 1]
        p_hh, p_hd, p_dd = covariance.unbind(-1)
        # Predict (the Jacobian of the model at the estimate; sqrt'(h) kept finite near empty).
        predicted = self.model_step(level, inflow, disturbance)
        a = 1.0 - self.outlet_coefficient * self.dt / (
            self.area * 2.0 * level.clamp(min=1e-2).sqrt()
        )
        b = self.dt / self.area if self.offset_free else 0.0
        q_d = self.q_disturbance if self.offset_free else 0.0
        n_hh = a * a * p_hh + 2 * a * b * p_hd + b * b * p_dd + self.q_level
        n_hd = a * p_hd + b * p_dd
        n_dd = p_dd + q_d
        # Correct with the measurement y = h + v.
        innovation_var = n_hh + self.r_measurement
        gain_h, gain_d = n_hh / innovation_var, n_hd / innovation_var
        innovation = measurement - predicted
        new_state = torch.stack(
            [predicted + gain_h * innovation, disturbance + gain_d * innovation], -1
        )
        new_state[..., 0].clamp_(0.0, self.level_max)
        new_cov = torch.stack(
            [n_hh - gain_h * n_hh, n_hd - gain_h * n_hd, n_dd - gain_d * n_hd], dim=-1
        )
        return new_state, new_cov

    def steady_inflow(self, disturbance: torch.Tensor, setpoint: torch.Tensor) -> torch.Tensor:
        """The inflow (m^3/s) that holds the model at ``setpoint`` (m): ``k0 sqrt(s) - d``."""
        return self.outlet_coefficient * setpoint.clamp(min=0.0).sqrt() - disturbance
