"""Paired evaluation: every policy from the same starts, against the exact optimum.

==================  ========================================================================
``harness.py``      :func:`evaluate` (the paired evaluation), :class:`Evaluation`, the baselines
                    and optimum by their result names, the score against them
``write.py``        ``results.json``, ``comparison.md`` and the figures of an evaluation
``saved.py``        a saved agent rebuilt from its checkpoint, and the plant it is judged on
``conditions.py``   condition sets: one agent judged on many plants (``conditions=<set>``)
``cli.py``          ``python -m rl4eng.evaluate``: its checks, its command line, its job
==================  ========================================================================

The names below are importable from ``rl4eng.evaluate`` itself; each is looked up in its module
on first use, so that ``python -m rl4eng.evaluate`` sets up its signal handling before torch,
TorchRL and Hydra are imported.
"""

from __future__ import annotations

from typing import Any

#: the names importable from ``rl4eng.evaluate``, by the module each lives in.
_MODULES = {
    "harness": (
        "Evaluation",
        "PolicyResult",
        "agent_result_name",
        "evaluate",
        "reference_policies",
        "rollout_episodes",
        "score_against",
    ),
    "write": (
        "changed_plant_line",
        "check_start",
        "comparison_table",
        "figure_options",
        "plant_changes",
        "write_json",
        "write_outputs",
    ),
    "saved": ("unpinned_data",),
    "conditions": ("condition_params", "conditions_table", "evaluate_conditions"),
    "cli": (
        "evaluate_checkpoint",
        "main",
        "prepare_checkpoint",
        "validate",
    ),
}
_HOME = {name: module for module, names in _MODULES.items() for name in names}
__all__ = sorted(_HOME)  # each name is listed once, in _MODULES


def __getattr__(name: str) -> Any:
    module = _HOME.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(f"{__name__}.{module}"), name)


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
