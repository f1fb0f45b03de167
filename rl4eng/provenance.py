"""What made a result: the code, the libraries, the machine, the command and the time.

:func:`provenance` returns a small JSON-ready record that ``rl4eng.evaluate.write_outputs`` puts
into every ``results.json`` (key ``"provenance"``), so a number can always be traced back to the
commit and the library versions that produced it. :func:`differences` compares the records of
several runs; the sweep report says when its runs came from different commits or versions (their
numbers may then differ for reasons no seed explains).

Only the standard library is used here (the report imports this without torch): the versions come
from the installed distributions' metadata, the commit from ``git`` (absent outside a checkout,
e.g. a wheel install: then ``"commit"`` is ``None``).
"""

from __future__ import annotations

import datetime
import hashlib
import inspect
import os
import platform
import subprocess
import sys
from collections.abc import Mapping, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

__all__ = ["LIBRARIES", "differences", "git_state", "plant_source", "provenance"]

#: the distributions whose versions decide the numbers (their names on PyPI).
LIBRARIES = ("torch", "torchrl", "tensordict", "hydra-core", "numpy")

#: the checkout of this package (the folder above ``rl4eng/``).
_SOURCE = Path(__file__).resolve().parent.parent


def _version(distribution: str) -> str | None:
    try:
        return metadata.version(distribution)
    except metadata.PackageNotFoundError:
        return None


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(
            ["git", "-C", str(_SOURCE), *args],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip()


def git_state() -> dict[str, Any]:
    """The commit of the rl4eng checkout and whether its tracked files differ from it.

    Returns:
        ``{"commit": sha or None, "dirty": bool or None}`` (``None``: not a git checkout, or no
        ``git`` on the machine).
    """
    commit = _git("rev-parse", "HEAD")
    if not commit:
        return {"commit": None, "dirty": None}
    # Ignored files (run folders, caches, the venv) are not the code; a new untracked module is.
    status = _git("status", "--porcelain")
    return {"commit": commit, "dirty": None if status is None else bool(status)}


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def plant_source(plant: Any) -> dict[str, Any] | None:
    """The file a plant defined outside rl4eng (a user's plugin) comes from, and its SHA-256.

    The commit records rl4eng's own plants; a plugin's physics lives in the user's file, and
    two versions of it give different numbers under one commit. ``None`` for a plant of the
    package, or one whose source file cannot be read.

    Returns:
        ``{"module", "file", "sha256"}``.
    """
    cls = type(plant)
    try:
        path = Path(inspect.getsourcefile(cls) or "").resolve()
        data = path.read_bytes()
    except (OSError, TypeError):
        return None
    if (_SOURCE / "rl4eng") in path.parents:
        return None
    return {"module": cls.__module__, "file": str(path), "sha256": hashlib.sha256(data).hexdigest()}


def provenance(*, threads: int | None = None, plant: Any = None) -> dict[str, Any]:
    """The record of what is producing a result now.

    Args:
        threads: the torch CPU threads the run used (``None``: read from torch, if loaded).
        plant: the plant evaluated: one defined outside rl4eng adds ``"plant_source"``
            (:func:`plant_source`).

    Returns:
        ``{"commit", "dirty", "versions": {library: version}, "python", "cpu", "cpu_count",
        "threads", "command", "time"}`` (and ``"plant_source"``); ``time`` is local ISO 8601
        with its UTC offset.
    """
    if threads is None and "torch" in sys.modules:
        threads = sys.modules["torch"].get_num_threads()
    argv = list(sys.argv)
    if argv and argv[0].endswith(("__main__.py", ".py")):
        # `python -m rl4eng.train` leaves the module's file in argv[0]: name it as it was typed.
        module = getattr(sys.modules.get("__main__"), "__spec__", None)
        if module is not None and module.name:
            argv[0] = f"python -m {module.name.removesuffix('.__main__')}"
    record = {
        **git_state(),
        "versions": {name: _version(name) for name in LIBRARIES},
        "python": platform.python_version(),
        "cpu": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "threads": threads,
        "command": " ".join(argv),
        "time": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
    }
    source = None if plant is None else plant_source(plant)
    if source is not None:
        record["plant_source"] = source
    return record


def differences(records: Sequence[Mapping[str, Any] | None]) -> dict[str, list[Any]]:
    """What differs between runs' provenance that can change their numbers.

    Compares the commit, the dirty flag, the library versions and, among the runs of one plugin
    plant, its source file (``plant source (<module>)``: its SHA-256; not the time, the command
    or the machine, which differ between any two runs of a sweep).

    Returns:
        ``{"commit": [...], "torch": [...], ...}``: each differing item with its distinct values
        in order of first appearance (``None`` where a run has no record). Empty when all agree.
    """

    def items(record: Mapping[str, Any] | None) -> dict[str, Any]:
        record = record or {}
        out = {"commit": record.get("commit"), "dirty": record.get("dirty")}
        out.update((record.get("versions") or {}).items())
        source = record.get("plant_source")
        if source is not None:  # per plant: runs of two plants have two files
            key = f"plant source ({source['module']})"
            out[key] = f"{Path(source['file']).name} {source['sha256'][:12]}"
        return out

    flat = [items(r) for r in records]
    keys = list(dict.fromkeys(k for f in flat for k in f))
    out: dict[str, list[Any]] = {}
    for key in keys:
        values = list(dict.fromkeys(f.get(key) for f in flat))
        if key.startswith("plant source"):  # only the runs of that plant record it
            values = [v for v in values if v is not None]
        if len(values) > 1:
            out[key] = values
    return out
