"""Run folders: what a run leaves in one, and how a run claims its folder for itself.

A fresh run refuses a folder that holds another run's files (it would append to its logs and
replace its checkpoint and results), and no two processes write one folder: the process writing a
run holds ``fcntl.flock`` on the folder's :data:`LOCK_NAME`, which the kernel releases when the
process ends, however it ends. A folder holding a symbolic link where a command writes
(:func:`linked_outputs`) is refused before Hydra writes its records there.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

try:
    import fcntl
except ImportError:  # Windows: no advisory locks; the used-folder check still applies
    fcntl = None

from rl4eng.cli import override_key
from rl4eng.errors import ConfigError
from rl4eng.io import link_error, open_no_follow
from rl4eng.run.checkpoint import CHECKPOINT_NAME, SEEDS_FILE

__all__ = [
    "LOCK_NAME",
    "RUN_FILES",
    "WRITTEN_FILES",
    "FolderClaim",
    "check_not_in_use",
    "claim_folder",
    "linked_outputs",
    "refuse_a_used_folder",
    "refuse_links",
    "used_folder_error",
]

#: what a run leaves in its folder: a fresh run refuses a folder holding any of them.
RUN_FILES = (
    CHECKPOINT_NAME,
    "results.json",
    "failed.json",
    "config.yaml",
    "comparison.md",
    "logs",
    "tensorboard",
    "wandb",
    SEEDS_FILE,
)
#: the lock file of a run folder (``fcntl.flock``: held by the process writing into it).
LOCK_NAME = ".rl4eng.lock"


class FolderClaim:
    """What a run knows about its folder: it held a run before, it is being written."""

    held_a_run = False
    writing = False


def _folder_key() -> str:
    try:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        multirun = HydraConfig.get().mode == RunMode.MULTIRUN
    except ValueError:  # a plain import
        return "the run folder"
    return "hydra.sweep.dir" if multirun else "hydra.run.dir"


def used_folder_error(
    folder: Path, key: str = "hydra.run.dir", *, command: str = "train"
) -> ConfigError | None:
    """The error for a fresh run into ``folder`` when it holds another run's files (else None).

    ``command`` is the one refused: ``train`` (a new run would mix with the old one) or
    ``evaluate`` (its results.json and comparison.md would replace the run's).
    """
    found = [name for name in RUN_FILES if (folder / name).exists()]
    if not found:
        return None
    if command == "evaluate":
        return ConfigError(
            f"{key}={folder} holds a run ({', '.join(found)}); an evaluation would overwrite its "
            f"results: give a fresh {key} (drop it: evaluate makes one under outputs/evaluate/)"
        )
    if (folder / CHECKPOINT_NAME).is_file():
        ways = (
            f"continue that run with `python -m rl4eng.train resume={folder}`, or give a fresh "
            f"{key}"
        )
    else:
        ways = f"it has no checkpoint to resume=: give a fresh {key}, or delete the folder"
    return ConfigError(
        f"{key}={folder} holds another run ({', '.join(found)}); a new run would mix with it: "
        f"{ways}"
    )


def _in_use_error(out_dir: Path) -> ConfigError:
    return ConfigError(
        f"{out_dir} is in use: another process is writing a run into it; wait for it to end, "
        f"or give a fresh {_folder_key()}"
    )


#: what the commands write at the top of a run folder besides :data:`RUN_FILES` (and figures,
#: ``*.png``): Hydra's records and job log, the lock, a sweep's record, a report.
WRITTEN_FILES = (
    *RUN_FILES,
    LOCK_NAME,
    ".hydra",
    "train.log",
    "evaluate.log",
    "multirun.yaml",
    "report.md",
    "report.csv",
)


def linked_outputs(folder: Path) -> list[Path]:
    """The symbolic links in ``folder`` at a name a command writes (a write would follow them).

    That is every name of :data:`WRITTEN_FILES` and every figure (``*.png``) at the top, and
    everything below ``.hydra/`` and ``logs/`` but the exclusively created temporary files of
    :func:`rl4eng.io.atomic_write` (``.NAME.*.tmp``), which no write follows.
    """
    if not folder.is_dir():
        return []
    found = [
        entry
        for entry in sorted(folder.iterdir())
        if entry.is_symlink() and (entry.name in WRITTEN_FILES or entry.suffix == ".png")
    ]
    for below in (".hydra", "logs"):
        root = folder / below
        if root.is_symlink() or not root.is_dir():
            continue
        for parent, dirs, files in os.walk(root):  # never into a linked folder
            for name in sorted(dirs + files):
                path = Path(parent) / name
                temporary = name.startswith(".") and name.endswith(".tmp")
                if path.is_symlink() and not temporary:
                    found.append(path)
    return found


def refuse_links(folder: Path, *, jobs: bool = False) -> None:
    """Raise the one-line error of :func:`rl4eng.io.link_error` for the first planted link.

    Args:
        folder: a run folder (or a sweep's, with ``jobs``: its job folders are checked too).
        jobs: check the folders one level below as well.
    """
    folders = [folder]
    if jobs and folder.is_dir():
        folders += [p for p in sorted(folder.iterdir()) if p.is_dir() and not p.is_symlink()]
    for each in folders:
        found = linked_outputs(each)
        if found:
            raise link_error(found[0])


def _open_lock(out_dir: Path, mode: str):
    return open_no_follow(out_dir / LOCK_NAME, mode)


def check_not_in_use(out_dir: Path) -> None:
    """Raise the error of :func:`claim_folder` if a process holds ``out_dir``'s lock now."""
    if fcntl is None or not (out_dir / LOCK_NAME).is_file():
        return
    with _open_lock(out_dir, "rb") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise _in_use_error(out_dir) from None
        fcntl.flock(lock, fcntl.LOCK_UN)


def claim_folder(
    out_dir: Path,
    stack: contextlib.ExitStack,
    folder: FolderClaim,
    *,
    resuming: bool,
    command: str = "train",
) -> None:
    """Lock ``out_dir`` for this process (until ``stack`` closes); a fresh run wants it unused.

    Taking the lock changes nothing in the folder. ``command`` names the command claiming it
    (:func:`used_folder_error`).

    Raises:
        ConfigError: another process holds the lock (two runs writing one folder), or a fresh
            run's folder holds another run's files.
    """
    try:
        refuse_links(out_dir)
    except ConfigError:
        folder.held_a_run = True  # a failure record would go through the link too
        raise
    error = None if resuming else used_folder_error(out_dir, _folder_key(), command=command)
    if error is None:
        lock = _open_lock(out_dir, "ab")  # held until the stack closes
        stack.callback(lock.close)
        if fcntl is not None:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                folder.held_a_run = True
                raise _in_use_error(out_dir) from None
        # Checked again under the lock: a run that finished into it meanwhile is refused too.
        error = None if resuming else used_folder_error(out_dir, _folder_key(), command=command)
    folder.held_a_run = resuming or error is not None
    if error is not None:
        raise error


def _literal_dir(args: list[str], key: str) -> Path | None:
    """The folder ``key=`` names on the command line, if it is given without interpolations."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    given = [o for o in args if not o.startswith("-") and override_key(o) == key]
    if not given:
        return None
    try:
        value = OverridesParser.create().parse_overrides(given[-1:])[0].value()
    except Exception:  # a syntax error: the pre-flight names it
        return None
    if not isinstance(value, str) or "${" in value:
        return None
    return Path(value)


def refuse_a_used_folder(args: list[str], *, command: str = "train") -> None:
    """A fresh run (or sweep) into a folder that holds another one: refused before Hydra starts.

    Hydra writes ``.hydra/`` into the run folder before the run itself can look, so a folder
    named on the command line is checked here; :func:`claim_folder` checks again (and locks).
    ``command``: ``train`` or ``evaluate`` (:func:`used_folder_error`).
    """
    if any(a in ("-m", "--multirun") for a in args):
        sweep = _literal_dir(args, "hydra.sweep.dir")
        if sweep is not None:
            refuse_links(sweep, jobs=True)
        if sweep is not None and (sweep / "multirun.yaml").is_file() and command == "evaluate":
            raise ConfigError(
                f"hydra.sweep.dir={sweep} holds a sweep (multirun.yaml); evaluations would mix "
                "with its runs: give a fresh hydra.sweep.dir"
            )
        if sweep is not None and (sweep / "multirun.yaml").is_file():
            raise ConfigError(
                f"hydra.sweep.dir={sweep} holds another sweep (multirun.yaml); a new one would mix "
                f"with it: continue it with `python -m rl4eng.train -m resume={sweep}`, or give "
                "a fresh hydra.sweep.dir"
            )
        return
    folder = _literal_dir(args, "hydra.run.dir")
    if folder is not None:
        refuse_links(folder)
        error = used_folder_error(folder, command=command)
        if error is not None:
            raise error
        check_not_in_use(folder)
