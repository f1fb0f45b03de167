"""The error every command turns into one line: a configuration value that cannot work."""

from __future__ import annotations

__all__ = ["ConfigError"]


class ConfigError(ValueError):
    """A configuration value that cannot work; the message names the value and the fix."""
