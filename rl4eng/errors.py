"""The error every command turns into one line: a configuration value that cannot work."""

from __future__ import annotations

__all__ = ["ConfigError", "NonFiniteError"]


class ConfigError(ValueError):
    """A configuration value that cannot work; the message names the value and the fix."""


class NonFiniteError(RuntimeError):
    """A NaN or an infinity where a result was to be: a loss, a gradient, a weight, a return.

    Nothing that looks like a result is written after it; the message names the quantity.
    """
