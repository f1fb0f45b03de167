"""Run folders: what a run leaves in one, and how a run claims its folder for itself.

A fresh run refuses a folder that holds another run's files (it would append to its logs and
replace its checkpoint and results), and no two processes write one folder: the process writing a
run holds ``fcntl.flock`` on the folder's :data:`LOCK_NAME`, which the kernel releases when the
process ends, however it ends.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

try:
    import fcntl
except ImportError:  # Windows: no advisory locks; the used-folder check still applies
    fcntl = None

from rl4eng.checkpoint import CHECKPOINT_NAME
from rl4eng.cli import override_key
from rl4eng.errors import ConfigError

__all__ = [
    "LOCK_NAME",
    "RUN_FILES",
    "FolderClaim",
    "check_not_in_use",
    "claim_folder",
    "refuse_a_used_folder",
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


def check_not_in_use(out_dir: Path) -> None:
    """Raise the error of :func:`claim_folder` if a process holds ``out_dir``'s lock now."""
    if fcntl is None or not (out_dir / LOCK_NAME).is_file():
        return
    with open(out_dir / LOCK_NAME, "rb") as lock:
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
    error = None if resuming else used_folder_error(out_dir, _folder_key(), command=command)
    if error is None:
        lock = open(out_dir / LOCK_NAME, "ab")  # noqa: SIM115 (held until the stack closes)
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
        error = used_folder_error(folder, command=command)
        if error is not None:
            raise error
        check_not_in_use(folder)
