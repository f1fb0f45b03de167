"""Writing files so that a kill, a full disk or a planted link never leaves a wrong one.

Every file a command writes goes through this module. Whole files (``results.json``,
``config.yaml``, ``checkpoint.pt``, ``comparison.md``, the figures, a trimmed CSV log, the
report) go through :func:`atomic_write`: the bytes go to a new temporary file with a unique name
in the same folder (created exclusively, so a symlink planted under that name is never
followed), are flushed to disk, get the mode any other file written here gets (the umask's, not
``mkstemp``'s private 0600, so teammates on a cluster can read results), and only then is the
temporary renamed over the target. A reader sees the old file or the new one, never half of one.
Files written as they grow (the job log, the CSV metrics, a benchmark's log) and the run
folder's lock are opened by :func:`open_no_follow`.

No write goes through a symbolic link: a link at a target's name is refused (:func:`refuse_link`,
a one-line :class:`~rl4eng.errors.ConfigError`), and the files opened in place are opened with
``O_NOFOLLOW``, so a link planted after the check is not followed either.
"""

from __future__ import annotations

import errno
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

from rl4eng.errors import ConfigError

__all__ = ["atomic_write", "open_no_follow", "refuse_link", "write_json"]


def _umask_mode() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def link_error(path: str | Path) -> ConfigError:
    """The one-line error for a write refused because ``path`` is a symbolic link."""
    path = Path(path)
    try:
        target = f" (to {os.readlink(path)})"
    except OSError:
        target = ""
    return ConfigError(
        f"{path} is a symbolic link{target}: rl4eng writes its own files and never through a "
        "link; remove the link, or write into another folder"
    )


def refuse_link(path: str | Path) -> None:
    """Raise the one-line :class:`ConfigError` of :func:`link_error` if ``path`` is a link."""
    if Path(path).is_symlink():
        raise link_error(path)


#: os.open flags of :func:`open_no_follow`'s modes (never through a link: ``O_NOFOLLOW``).
_OPEN_FLAGS = {
    "a": os.O_WRONLY | os.O_APPEND | os.O_CREAT,
    "a+": os.O_RDWR | os.O_APPEND | os.O_CREAT,
    "w": os.O_WRONLY | os.O_TRUNC | os.O_CREAT,
    "r": os.O_RDONLY,
}


def open_no_follow(path: str | Path, mode: str = "a", **kwargs: Any) -> IO[Any]:
    """``open(path, mode)`` that refuses a symbolic link at ``path`` (``O_NOFOLLOW``).

    Args:
        path: the file (its folder must exist).
        mode: ``a``, ``a+``, ``w`` or ``r``, with ``b`` for a binary file.
        kwargs: what :func:`open` takes besides (``encoding``, ``errors``, ``newline``).

    Raises:
        ConfigError: ``path`` is a symbolic link.
    """
    flags = _OPEN_FLAGS[mode.replace("b", "")] | getattr(os, "O_NOFOLLOW", 0)
    flags |= getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags, 0o666)
    except OSError as exc:
        if exc.errno == errno.ELOOP or Path(path).is_symlink():
            raise link_error(path) from None
        raise
    return os.fdopen(fd, mode, **kwargs)


def atomic_write(
    path: str | Path, data: str | bytes | Callable[[IO[bytes]], None], *, fsync: bool = False
) -> Path:
    """Write ``data`` (text, bytes, or a function that writes into a binary file) to ``path``.

    Args:
        path: the target; its folder must exist.
        data: what to write.
        fsync: flush to the disk before the rename (checkpoints: a power cut keeps the old one).

    Raises:
        ConfigError: ``path`` is a symbolic link (nothing is written).
        OSError: the write failed (``No space left on device`` names the path); the target is
            untouched and the temporary file removed.
    """
    path = Path(path)
    refuse_link(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            if callable(data):
                data(f)
            else:
                f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            if fsync:
                os.fsync(f.fileno())
        os.chmod(tmp, _umask_mode())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _json_default(value: Any) -> Any:
    import numpy as np

    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if hasattr(value, "tolist"):  # a torch tensor or a NumPy array
        return value.tolist()
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


def write_json(path: str | Path, data: Any) -> Path:
    """Write ``data`` as indented JSON, atomically (see :func:`atomic_write`)."""
    return atomic_write(path, json.dumps(data, indent=2, default=_json_default) + "\n")
