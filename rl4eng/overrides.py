"""The command line's overrides as the config checks read them, apart from the Hydra glue.

:mod:`rl4eng.config` asks which settings the command line gave (``check_together``) and
:mod:`rl4eng.cli` sets them during the pre-flight; this module imports neither, so neither
imports the other through it.
"""

from __future__ import annotations

__all__ = ["override_key", "task_overrides"]


def override_key(override: str) -> str:
    """The key of a command-line override (``+a.b=1`` -> ``a.b``)."""
    return override.split("=", 1)[0].lstrip("+~")


#: the overrides of the config being checked by the pre-flight (see :func:`task_overrides`).
_preflight_overrides: list[str] = []


def task_overrides() -> list[str]:
    """The command line's overrides of the current job (or of the pre-flight's current check).

    Under Hydra: ``hydra.overrides.task``; during the pre-flight: the overrides being checked;
    otherwise (a plain import): none.
    """
    try:
        from hydra.core.hydra_config import HydraConfig

        return list(HydraConfig.get().overrides.task)
    except ValueError:  # not running under Hydra
        return list(_preflight_overrides)
