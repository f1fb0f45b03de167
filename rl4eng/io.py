"""Writing result files so that a kill, a full disk or a planted link never leaves a wrong one.

Every file rl4eng writes into a run folder (``results.json``, ``config.yaml``, ``checkpoint.pt``,
a trimmed CSV log) goes through :func:`atomic_write`: the bytes go to a new temporary file with a
unique name in the same folder (created exclusively, so a symlink planted under that name is
never followed), are flushed to disk, get the mode any other file written here gets (the umask's,
not ``mkstemp``'s private 0600, so teammates on a cluster can read results), and only then is the
temporary renamed over the target. A reader sees the old file or the new one, never half of one.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

__all__ = ["atomic_write", "write_json"]


def _umask_mode() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def atomic_write(
    path: str | Path, data: str | bytes | Callable[[IO[bytes]], None], *, fsync: bool = False
) -> Path:
    """Write ``data`` (text, bytes, or a function that writes into a binary file) to ``path``.

    Args:
        path: the target; its folder must exist.
        data: what to write.
        fsync: flush to the disk before the rename (checkpoints: a power cut keeps the old one).

    Raises:
        OSError: the write failed (``No space left on device`` names the path); the target is
            untouched and the temporary file removed.
    """
    path = Path(path)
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
