"""Saving and loading agents: one ``checkpoint.pt`` per run, written atomically.

A checkpoint holds the agent's ``state_dict`` (weights or table, target network, exploration
state), its extra state (optimiser, counters), the training progress, the loop state of an exact
resume (collector counters and carrier, plant state, RNGs, replay buffer: see
:func:`rl4eng.run.loop.loop_state`), the resolved config as plain data, and the env and algo
names. It is read back with ``torch.load(..., weights_only=True)`` only: a checkpoint from
elsewhere can hold tensors and plain containers, never code.
"""

from __future__ import annotations

import contextlib
import pickle
import pickletools
import re
import warnings
import zipfile
import zlib
from pathlib import Path
from typing import Any

import torch

from rl4eng.errors import ConfigError
from rl4eng.io import atomic_write
from rl4eng.models.legacy import upgrade_algo_config

__all__ = [
    "CHECKPOINT_NAME",
    "SEEDS_FILE",
    "checkpoint_in_use",
    "is_seeds_folder",
    "load_checkpoint",
    "non_finite_weights",
    "resolve_checkpoint",
    "restore_agent",
    "save_checkpoint",
    "seeds_checkpoints",
]

CHECKPOINT_NAME = "checkpoint.pt"
#: the record of a seeds run in its folder: its seeds and the command's overrides.
SEEDS_FILE = "seeds.json"


def is_seeds_folder(path: str | Path) -> bool:
    """Whether ``path`` is the folder of a ``seeds=[...]`` run (it holds :data:`SEEDS_FILE`)."""
    return (Path(path) / SEEDS_FILE).is_file()


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> Path:
    """Write ``payload`` to ``path`` atomically and durably (see :func:`rl4eng.io.atomic_write`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        return atomic_write(path, lambda f: torch.save(payload, f), fsync=True)
    except (OSError, RuntimeError) as exc:
        # torch.save reports a failed write (a full disk) as "[enforce fail at
        # inline_container.cc] unexpected pos": the OSError it met is the context.
        cause = exc if isinstance(exc, OSError) else exc.__context__
        if isinstance(cause, OSError) and cause.errno is not None:
            raise OSError(cause.errno, cause.strerror or str(cause), str(path)) from None
        raise


def resolve_checkpoint(path: str | Path) -> Path:
    """The checkpoint file of ``path`` (a file, or a run folder holding ``checkpoint.pt``)."""
    path = Path(path)
    if path.is_dir():
        seeds = seeds_checkpoints(path)
        if seeds:
            raise ConfigError(
                f"{path} is a seeds run ({SEEDS_FILE}): give one seed's folder, e.g. {seeds[0]}"
            )
        path = path / CHECKPOINT_NAME
    if not path.is_file():
        raise ConfigError(
            f"checkpoint {str(path)!r} does not exist: give a checkpoint.pt or its run folder"
        )
    return path


def seeds_checkpoints(path: str | Path) -> list[Path]:
    """The seed folders of a ``seeds=[...]`` run (its ``seeds.json`` beside ``seed<s>/``) that
    hold a checkpoint, in the order of their seeds; ``[]`` for any other path."""
    path = Path(path)
    if not (path.is_dir() and is_seeds_folder(path)):
        return []
    found = [p for p in path.glob("seed*") if p.name[4:].isdigit()]
    return sorted(
        (p for p in found if (p / CHECKPOINT_NAME).is_file()), key=lambda p: int(p.name[4:])
    )


#: the last checkpoint read, keyed by (path, modification time, size, map_location): a command
#: checks its checkpoint before Hydra starts and uses it in the job, and reads it once.
_last_read: tuple[tuple, dict[str, Any]] | None = None


def load_checkpoint(
    path: str | Path, *, map_location: str | torch.device = "cpu"
) -> dict[str, Any]:
    """Load a checkpoint with ``weights_only=True``; a corrupt or foreign file is a ConfigError.

    ``weights_only=True`` unpickles tensors and plain containers only: a file that names any
    other class or function (code that unpickling would run) is refused before it runs. The
    payload is shared by the callers of one command: treat it as read-only.
    """
    global _last_read
    path = resolve_checkpoint(path)
    stat = path.stat()
    key = (str(path.resolve()), stat.st_mtime_ns, stat.st_size, str(map_location))
    if _last_read is not None and _last_read[0] == key:
        return _last_read[1]
    payload = _read_checkpoint(path, map_location)
    _last_read = (key, payload)
    return payload


def _read_checkpoint(path: Path, map_location: str | torch.device) -> dict[str, Any]:
    _check_archive(path)
    try:
        with warnings.catch_warnings():
            # A foreign pickle's protocol warns before it is refused: the refusal says it all.
            warnings.filterwarnings("ignore", message="Detected pickle protocol")
            payload = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        found = re.search(r"unsupported global:? GLOBAL ([\w.]+)", str(exc), re.IGNORECASE)
        code = found.group(1) if found else _code_in_pickle(path)
        if code:
            raise ConfigError(
                f"checkpoint {str(path)!r} is refused: loading it would run code ({code}), so it "
                "is not a checkpoint rl4eng wrote (an rl4eng checkpoint holds only tensors and "
                "plain data); it was not loaded"
            ) from None
        raise ConfigError(
            f"checkpoint {str(path)!r} cannot be loaded: it is corrupt or not an rl4eng "
            f"checkpoint ({_reason(exc)})"
        ) from None
    except Exception as exc:
        raise ConfigError(
            f"checkpoint {str(path)!r} cannot be loaded: it is corrupt, truncated or not an "
            f"rl4eng checkpoint ({_reason(exc)})"
        ) from None
    if not isinstance(payload, dict) or "agent" not in payload or "config" not in payload:
        raise ConfigError(f"checkpoint {str(path)!r} is not an rl4eng checkpoint")
    config = payload["config"]
    if not isinstance(config, dict) or not all(
        isinstance(node, dict) and "name" in node
        for node in (config.get("env"), config.get("algo"), payload.get("env_config"))
    ):
        raise ConfigError(f"checkpoint {str(path)!r} is not an rl4eng checkpoint (no run config)")
    if _has_interpolation(config):
        # A saved config is resolved plain data: an ${...} would be evaluated by OmegaConf.
        raise ConfigError(
            f"checkpoint {str(path)!r} is refused: its config holds an ${{...}} interpolation, "
            "and a saved config is plain data"
        )
    # rl4eng 0.1.0 chose the networks by flags on the algorithm: the same networks by name
    algo = upgrade_algo_config(config["algo"], source=f"checkpoint {str(path)!r}")
    if "keep_best" not in algo:
        # A run from before algo.keep_best judged its last policy: a resume goes on doing so.
        algo = {**algo, "keep_best": False}
    if algo.get("name") == "dqn" and "controller_cap" not in algo:
        # DQN's reward factor was capped at 100 times random actions' before this setting.
        algo = {**algo, "controller_cap": 100.0}
    if algo is not config["algo"]:
        payload = {**payload, "config": {**config, "algo": algo}}
    return payload


@contextlib.contextmanager
def checkpoint_in_use(path: str | Path):
    """Any error while a checkpoint's content is used becomes a ConfigError naming the file.

    A hand-edited checkpoint (a key removed, a value of the wrong type) passes the checks of
    :func:`load_checkpoint` and fails deep inside the code that rebuilds the agent.
    """
    try:
        yield
    except ConfigError as exc:
        text = str(exc)
        if str(path) in text or not text.startswith(("checkpoint ", "the checkpoint ")):
            raise
        raise ConfigError(f"{text} ({path})") from None
    except Exception as exc:
        raise ConfigError(
            f"checkpoint {str(path)!r} cannot be used: it does not hold what rl4eng writes "
            f"({type(exc).__name__}: {_reason(exc)}); use another checkpoint, or train again"
        ) from None


def _check_archive(path: Path) -> None:
    """Refuse a checkpoint whose zip entries fail their CRC-32 (``torch.load`` never checks).

    ``torch.save`` writes a zip archive with a checksum per entry; bytes changed inside a tensor
    (a damaged copy, a bad disk, a hand edit) would otherwise load as different weights and give a
    wrong score silently. A file that is no zip at all is left to ``torch.load`` to judge.
    """
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except zipfile.BadZipFile as exc:
        if zipfile.is_zipfile(path):  # a zip whose headers are damaged
            raise ConfigError(
                f"checkpoint {str(path)!r} is corrupt: {exc} (use another copy, or train again)"
            ) from None
        return
    except (OSError, EOFError, ValueError, zlib.error) as exc:
        raise ConfigError(
            f"checkpoint {str(path)!r} is corrupt: {_reason(exc)} (use another copy, or train again)"
        ) from None
    if bad is not None:
        raise ConfigError(
            f"checkpoint {str(path)!r} is corrupt: the checksum of its entry {bad} does not match "
            "its content (a damaged copy or an edited file; use another copy, or train again)"
        )


def _code_in_pickle(path: Path) -> str | None:
    """The first callable a pickle names that ``weights_only`` loading does not allow, or None.

    The opcodes are read, never executed (:func:`pickletools.genops`): a file that names
    ``os.system`` or ``builtins.open`` holds code, whatever else is wrong with it (a plain
    pickle, not a ``torch.save`` archive, fails the weights-only reader before it reaches the
    name). ``None`` when it names none, or cannot be parsed that far (then it is corrupt).
    """
    from torch._weights_only_unpickler import _get_allowed_globals

    allowed = set(_get_allowed_globals())
    try:
        if zipfile.is_zipfile(path):
            with zipfile.ZipFile(path) as archive:
                entry = next(n for n in archive.namelist() if n.endswith("data.pkl"))
                data = archive.read(entry)
        else:
            data = path.read_bytes()
    except (OSError, StopIteration, zipfile.BadZipFile, EOFError, ValueError, zlib.error):
        return None
    strings: list[str] = []
    try:
        for opcode, arg, _ in pickletools.genops(data):
            if opcode.name in ("GLOBAL", "INST"):
                name = str(arg).replace(" ", ".")
            elif opcode.name == "STACK_GLOBAL" and len(strings) >= 2:
                name = f"{strings[-2]}.{strings[-1]}"
            else:
                if isinstance(arg, str):
                    strings.append(arg)
                continue
            if name not in allowed:
                return name
    except Exception:  # a damaged stream: what it names up to there is all that can be known
        return None
    return None


def _has_interpolation(value: Any) -> bool:
    if isinstance(value, str):
        return "${" in value
    if isinstance(value, dict):
        return any(_has_interpolation(k) or _has_interpolation(v) for k, v in value.items())
    if isinstance(value, (list, tuple)):
        return any(_has_interpolation(v) for v in value)
    return False


def _reason(exc: BaseException) -> str:
    """The part of a torch.load error that says what is wrong, in one short line."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(exc))
    found = re.search(r"WeightsUnpickler error:\s*(.+)", text)
    if found:
        text = found.group(1)
    text = " ".join(text.split())
    first = text.split(". ")[0].rstrip(".")
    return (first or type(exc).__name__)[:160]


def non_finite_weights(state: Any, prefix: str = "") -> list[str]:
    """The names of the floating-point tensors in ``state`` (an agent's ``state_dict``, nested
    dicts and lists) that hold a NaN or an infinity."""
    if isinstance(state, torch.Tensor):
        finite = not state.is_floating_point() or bool(torch.isfinite(state).all())
        return [] if finite else [prefix or "a tensor"]
    if isinstance(state, dict):
        items = state.items()
    elif isinstance(state, (list, tuple)):
        items = enumerate(state)
    else:
        return []
    found = []
    for key, value in items:
        found += non_finite_weights(value, f"{prefix}.{key}" if prefix else str(key))
    return found


def restore_agent(agent, payload: dict[str, Any]) -> None:
    """Load a checkpoint's weights and extra state into a freshly built ``agent``.

    Raises:
        ConfigError: the checkpoint is of another plant or algorithm, or does not fit the agent
            (another network size, a hand-edited file).
    """
    if payload.get("algo") != agent.name:
        raise ConfigError(
            f"the checkpoint is a run of algo={payload.get('algo')}, not algo={agent.name}"
        )
    broken = non_finite_weights(payload.get("agent"))
    if broken:
        # Valid checksums say the file is as written, not that what was written is a result.
        raise ConfigError(
            f"the checkpoint holds non-finite weights (NaN or inf in {', '.join(broken[:3])}"
            f"{', ...' if len(broken) > 3 else ''}): its agent cannot be judged or trained on; "
            "use another checkpoint, or train again"
        )
    try:
        agent.load_state_dict(payload["agent"])
        agent.load_extra_state(payload["extra"])
    except (RuntimeError, KeyError, ValueError, TypeError, AttributeError) as exc:
        raise ConfigError(
            f"the checkpoint does not fit algo={agent.name}: {' '.join(str(exc).split())[:200]}"
        ) from None
