"""Writing files so that a kill, a full disk or a planted link never leaves a wrong one.

Every file a command writes goes through this module. Whole files (``results.json``,
``config.yaml``, ``checkpoint.pt``, ``comparison.md``, the figures, a trimmed CSV log, the
report) go through :func:`atomic_write`: the bytes go to a new temporary file with a unique name
in the same folder (created exclusively, so a symlink planted under that name is never
followed), are flushed to disk, get the mode any other file written here gets (the umask's, not
``mkstemp``'s private 0600, so teammates on a cluster can read results), and only then is the
temporary renamed over the target. A reader sees the old file or the new one, never half of one.

JSON is written strict (:func:`write_json`): a NaN or an infinity, which no strict parser reads,
is written as ``null``, and the file's top level lists where and what it was (``"non_finite"``).

Files written as they grow (the job log, the CSV metrics, a benchmark's log) and the run
folder's lock are opened by :func:`open_no_follow`.

No write goes through a symbolic link: a link at a target's name is refused (:func:`refuse_link`,
a one-line :class:`~rl4eng.errors.ConfigError`), and the files opened in place are opened with
``O_NOFOLLOW``, so a link planted after the check is not followed either.
"""

from __future__ import annotations

import errno
import json
import math
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

from rl4eng.errors import ConfigError

__all__ = [
    "NON_FINITE_KEY",
    "atomic_write",
    "open_no_follow",
    "refuse_link",
    "to_strict_json",
    "write_json",
]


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


#: the key under which :func:`write_json` lists the values it wrote as null.
NON_FINITE_KEY = "non_finite"


def _plain(value: Any, path: str, non_finite: dict[str, str]) -> Any:
    """``value`` as plain JSON data, each NaN or infinity replaced by None (noted by path: the
    elements of a list share one, ``returns[]``)."""
    if isinstance(value, dict):
        return {
            k: _plain(v, f"{path}.{k}" if path else str(k), non_finite) for k, v in value.items()
        }
    if isinstance(value, (list, tuple)):
        return [_plain(v, f"{path}[]", non_finite) for v in value]
    if isinstance(value, (str, bool, int)) or value is None:
        return value
    if isinstance(value, float):
        if math.isfinite(value):
            return value
        kind = "NaN" if math.isnan(value) else ("Infinity" if value > 0 else "-Infinity")
        kinds = set(filter(None, non_finite.get(path or ".", "").split(", "))) | {kind}
        non_finite[path or "."] = ", ".join(sorted(kinds))
        return None
    import numpy as np

    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return _plain(value.item(), path, non_finite)
    if hasattr(value, "tolist"):  # a torch tensor or a NumPy array
        return _plain(value.tolist(), path, non_finite)
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


def to_strict_json(data: Any, **dumps: Any) -> str:
    """``data`` as strict JSON text: NaN and infinities become ``null``.

    A dict gets the key ``"non_finite"``: ``{path: "NaN" | "Infinity" | "-Infinity"}`` of the
    values written as null (``"policies.mpc_forecast.forecast_mae": "NaN"``; a list's elements
    share one path, ``"policies.dqn.returns[]"``), so a reader knows why a number is missing;
    nothing is added when every value is finite.
    """
    non_finite: dict[str, str] = {}
    plain = _plain(data, "", non_finite)
    if non_finite and isinstance(plain, dict):
        plain[NON_FINITE_KEY] = non_finite
    return json.dumps(plain, allow_nan=False, **dumps)


def write_json(path: str | Path, data: Any) -> Path:
    """Write ``data`` as indented strict JSON (:func:`to_strict_json`), atomically
    (see :func:`atomic_write`)."""
    return atomic_write(path, to_strict_json(data, indent=2) + "\n")
