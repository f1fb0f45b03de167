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

from rl4eng.control.dp import (
    DPPolicy,
    DPSolution,
    Refinement,
    TooManyStatesError,
    refine_check,
    solve,
)
from rl4eng.control.model import StepFn, StepModel
from rl4eng.control.mpc import MPC, StepModelEnv
from rl4eng.control.pid import PID, PIDMemory
from rl4eng.control.tuning import Tuning, simulate_returns, tune, tune_pid

__all__ = [
    "MPC",
    "PID",
    "DPPolicy",
    "DPSolution",
    "PIDMemory",
    "Refinement",
    "StepFn",
    "StepModel",
    "StepModelEnv",
    "TooManyStatesError",
    "Tuning",
    "refine_check",
    "simulate_returns",
    "solve",
    "tune",
    "tune_pid",
]
