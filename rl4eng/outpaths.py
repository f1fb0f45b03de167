"""Checks that a command's output path can be written, made before the command does any work.

A benchmark that runs for minutes and then fails to write its report loses it; these checks
answer at once, in one line naming the option, the path and the fix. Each returns that line, or
``None`` when the path will do; the command prints it as ``rl4eng: error: ...`` and exits 2.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

__all__ = ["output_dir_problem", "output_file_problem"]


def _folder_problem(folder: Path, path: Path, option: str) -> str | None:
    """Why ``folder`` (where ``path`` goes) cannot be made or written into.

    The nearest folder of ``folder`` that exists decides.
    """
    ancestor = folder
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        return f"{option} {path} cannot be created: {ancestor} is a file, not a folder"
    try:  # the real test: os.access says yes to root even on a read-only file system
        probe = tempfile.mkdtemp(dir=ancestor, prefix=".rl4eng-write-test-")
        os.rmdir(probe)
    except OSError as exc:
        return (
            f"{option} {path} cannot be written: {ancestor} is not writable "
            f"({exc.strerror or exc}); give {option} a path in a writable folder"
        )
    return None


def output_file_problem(path: str | Path, option: str = "--out") -> str | None:
    """Why the file ``path`` cannot be written (``None``: it can; an existing file is replaced).

    Args:
        path: the file the command will write.
        option: how the command line names it (``"--out"``), for the message.
    """
    path = Path(path).absolute()
    if path.is_dir():
        return (
            f"{option} {path} is a folder: give a file name (e.g. {option} {path / 'report.json'})"
        )
    return _folder_problem(path.parent, path, option)


def output_dir_problem(path: str | Path, option: str = "--out") -> str | None:
    """Why the folder ``path`` cannot be made or written into (``None``: it can).

    Args:
        path: the folder the command will write its files into (made if missing).
        option: how the command line names it (``"--out"``), for the message.
    """
    path = Path(path).absolute()
    if path.exists() and not path.is_dir():
        return (
            f"{option} {path} is a file, not a folder: give {option} a folder (it is made if "
            "missing)"
        )
    return _folder_problem(path, path, option)
