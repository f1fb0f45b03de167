"""Controllers any plant gets from its one-step model: PID, tuner, MPC and the DP optimum.

=================  ======================================================================
``model``          :class:`StepModel`: a plant's control step as the planners read it
``dp``             finite-horizon dynamic programme over a grid of the state (the optimum)
``pid``            a batched PID policy with filtered derivative and anti-windup
``tuning``         parameter search for a baseline on training draws of the plant
``mpc``            certainty-equivalent receding-horizon control from the model
=================  ======================================================================
"""

from __future__ import annotations

from rl4eng.control.model import StepFn, StepModel

__all__ = ["StepFn", "StepModel"]
