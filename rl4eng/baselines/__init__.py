"""Classical baselines of every env: the yardsticks a learned controller must beat.

Each baseline is a :class:`~rl4eng.policy.FixedPolicy`, a batched TensorDict policy with the same
interface as a trained agent's, so the evaluation harness runs them all through one loop.

=========  ==========================================================================
env        baselines (names as in :func:`make_baselines`)
=========  ==========================================================================
tank       ``pid`` (the chapter's), ``pid_tuned`` (anti-windup, tuned), ``random``
battery    ``hold`` (never use the battery), ``rule`` (the chapter's), ``rule_tuned``,
           ``random``
gridworld  ``random``
=========  ==========================================================================

The tuned baselines are tuned on training initial states drawn with ``tune_seed`` (see
:mod:`rl4eng.baselines.tuning`), never on the evaluation seeds. Building them takes well under a
second.

Adding an env: write a function ``env -> {name: policy}`` and register it in :data:`BASELINES`.
"""

from __future__ import annotations

from collections.abc import Callable

from rl4eng.baselines.pid import CHAPTER_GAINS, PIDPolicy, chapter_pid, nearest_index, pid_output
from rl4eng.baselines.random import RandomPolicy
from rl4eng.baselines.rules import CHAPTER_THRESHOLDS, HoldPolicy, RulePolicy, rule_action
from rl4eng.baselines.tuning import (
    PIDTuning,
    RuleTuning,
    tune_pid,
    tune_rule,
    tuned_pid,
    tuned_rule,
)
from rl4eng.envs.base import EngineeringEnv
from rl4eng.policy import FixedPolicy

__all__ = [
    "BASELINES",
    "CHAPTER_GAINS",
    "CHAPTER_THRESHOLDS",
    "HoldPolicy",
    "PIDPolicy",
    "PIDTuning",
    "RandomPolicy",
    "RulePolicy",
    "RuleTuning",
    "battery_baselines",
    "chapter_pid",
    "gridworld_baselines",
    "make_baselines",
    "nearest_index",
    "pid_output",
    "rule_action",
    "tank_baselines",
    "tune_pid",
    "tune_rule",
    "tuned_pid",
    "tuned_rule",
]


def tank_baselines(env: EngineeringEnv, *, tune_seed: int = 12345) -> dict[str, FixedPolicy]:
    """The tank's baselines: ``pid`` (chapter), ``pid_tuned`` and ``random`` (seed 0)."""
    return {
        "pid": chapter_pid(env),
        "pid_tuned": tuned_pid(env, tune_seed=tune_seed),
        "random": RandomPolicy(env, seed=0),
    }


def battery_baselines(env: EngineeringEnv, *, tune_seed: int = 12345) -> dict[str, FixedPolicy]:
    """The battery's baselines: ``hold``, ``rule`` (chapter), ``rule_tuned``, ``random``."""
    return {
        "hold": HoldPolicy(),
        "rule": RulePolicy(*CHAPTER_THRESHOLDS),
        "rule_tuned": tuned_rule(env, tune_seed=tune_seed),
        "random": RandomPolicy(env, seed=0),
    }


def gridworld_baselines(env: EngineeringEnv, *, tune_seed: int = 12345) -> dict[str, FixedPolicy]:
    """The grid world's baseline: ``random`` (seed 0); ``tune_seed`` is unused."""
    return {"random": RandomPolicy(env, seed=0)}


#: registry: env name -> function ``(env, *, tune_seed) -> {baseline name: policy}``.
BASELINES: dict[str, Callable[..., dict[str, FixedPolicy]]] = {
    "tank": tank_baselines,
    "battery": battery_baselines,
    "gridworld": gridworld_baselines,
}


def make_baselines(env: EngineeringEnv, *, tune_seed: int = 12345) -> dict[str, FixedPolicy]:
    """Every baseline of ``env``, by name, the tuned ones tuned on starts drawn with ``tune_seed``.

    Args:
        env: an rl4eng env (any batch size; the policies work at every batch size).
        tune_seed: seed of the training initial states the tuned baselines are tuned on (keep it
            apart from the evaluation seeds, 1000 and up).

    Returns:
        ``{name: policy}``; the order is the table's in the module docstring.
    """
    try:
        build = BASELINES[env.name]
    except KeyError:
        raise ValueError(
            f"no baselines registered for env {env.name!r}: choose one of {sorted(BASELINES)}"
        ) from None
    return build(env, tune_seed=tune_seed)
