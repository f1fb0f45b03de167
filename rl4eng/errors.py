"""The errors every command turns into one line: a configuration value that cannot work, a
declared plant whose physics cannot be stepped, and a plant plugin that cannot be loaded."""

from __future__ import annotations

__all__ = ["ConfigError", "NonFiniteError", "PlantError", "PluginError"]


class ConfigError(ValueError):
    """A configuration value that cannot work; the message names the value and the fix."""


class NonFiniteError(RuntimeError):
    """A NaN or an infinity where a result was to be: a loss, a gradient, a weight, a return.

    Nothing that looks like a result is written after it; the message names the quantity.
    """


class PlantError(ValueError):
    """A declared plant's physics gave what no step can use: a missing rate, a next state or
    reward of the wrong shape, a NaN or an infinity. The message names the plant's method and
    what to return instead; the commands print it as one line (exit status 1).
    """


class PluginError(ImportError):
    """A plant plugin (an ``rl4eng.plants`` entry point or an ``RL4ENG_PLUGINS`` module) failed.

    Raised while ``rl4eng.plants`` is imported; its message is one line naming the plugin, what
    went wrong and the fix. The commands print it as ``rl4eng: error: ...`` (exit status 2)
    instead of a traceback (:func:`rl4eng._startup.exit_quietly_on_interrupt`).
    """
