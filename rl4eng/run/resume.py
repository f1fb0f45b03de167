"""Resuming a stopped run (``resume=RUN_DIR``) or a stopped sweep (``-m resume=SWEEP_DIR``).

A run's checkpoint (:func:`checkpoint_payload`) holds everything its continuation needs: the agent,
the loop state of an exact resume, the progress and the config the run was started with. Resuming
goes on with that config (the command line's overrides on top, :func:`resumed_config`) in the
same folder, to the results of a run that was never stopped. A sweep is resumed job by job: each
job's folder says whether it finished, stopped at a checkpoint or never got to one.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from rl4eng.agents import Agent
from rl4eng.cli import override_key, run_dir
from rl4eng.errors import ConfigError
from rl4eng.run.checkpoint import (
    CHECKPOINT_NAME,
    SEEDS_FILE,
    is_seeds_folder,
    load_checkpoint,
    resolve_checkpoint,
    restore_agent,
)
from rl4eng.run.folder import RUN_FILES, check_not_in_use, refuse_a_used_folder, refuse_links
from rl4eng.run.logs import truncate_csv_logs
from rl4eng.run.loop import TrainState

__all__ = [
    "CHECKPOINT_FORMAT",
    "checkpoint_payload",
    "continuation",
    "drop_after_checkpoint",
    "finished_results",
    "is_sweep_folder",
    "kept_override",
    "prepare_seeds_resume",
    "prepare_resume",
    "prepare_sweep_resume",
    "refuse_a_finished_run",
    "restore_run",
    "resumed_config",
    "sweep_job",
]

#: version of the checkpoint payload (2: with the loop state of an exact resume).
CHECKPOINT_FORMAT = 2


def checkpoint_payload(
    agent: Agent, state: TrainState, cfg: DictConfig, env_cfg: DictConfig, env_name: str
) -> dict[str, Any]:
    """What ``checkpoint.pt`` holds: the agent, the run's progress and loop state, its config."""
    return {
        "format": CHECKPOINT_FORMAT,
        "agent": agent.state_dict(),
        "extra": agent.extra_state(),
        "train": state.to_dict(),
        "loop": state.loop,
        "history": state.history,
        "config": OmegaConf.to_container(cfg, resolve=True),
        "env_config": OmegaConf.to_container(env_cfg, resolve=True),
        "env": env_name,
        "algo": agent.name,
    }


def restore_run(
    agent: Agent, payload: dict[str, Any], env_name: str, *, quiet: bool = False
) -> TrainState:
    """Load a checkpoint into a freshly built agent; the progress to continue from."""
    if payload.get("env") != env_name:
        raise ConfigError(
            f"the checkpoint is a run of env={payload.get('env')} algo={payload.get('algo')}, "
            f"not env={env_name} algo={agent.name}"
        )
    restore_agent(agent, payload)
    loop = payload.get("loop")
    if loop is None and not quiet:
        print(
            "note: this checkpoint has no loop state (an older rl4eng, or a run that had not "
            "started training): the run goes on from its frames, but not bit for bit"
        )
    return TrainState.from_dict(payload["train"], loop=loop)


def drop_after_checkpoint(out_dir: Path, frames: int) -> None:
    """Remove what a stopped attempt wrote after its checkpoint at ``frames``: a resume appends.

    That is a checkpoint save killed mid-write (its temporary file) and the CSV metric rows past
    the checkpoint (TensorBoard's are hidden by the logger: :func:`rl4eng.run.logs.make_logger`).
    """
    for stale in out_dir.glob(f".{CHECKPOINT_NAME}.*.tmp"):
        stale.unlink(missing_ok=True)
    truncate_csv_logs(out_dir, frames)


def resumed_config(
    payload: dict[str, Any], cfg: DictConfig, overrides: list[str]
) -> tuple[DictConfig, list[str]]:
    """The config a resumed run continues with, and the overrides applied on top.

    The base is the checkpoint's config (what the run was started with), so ``resume=RUN_DIR``
    alone continues the same run. Each ``key=value`` of ``overrides`` (the resume command line)
    takes its value from ``cfg``, the config Hydra composed (and type-checked) from that same
    command line. The group choices ``env=``/``algo=`` must name the checkpoint's own (checked by
    :func:`prepare_resume`) and ``hydra...`` overrides configure Hydra, so neither is applied.

    What the run was trained with cannot change: the seed, the plant (``env.*``: judge the agent
    on another plant with ``rl4eng.evaluate checkpoint=``) and the algorithm's settings
    (``algo.*``), but for ``algo.total_frames``, which may grow to train for longer.
    """
    resumed = OmegaConf.create(payload["config"])
    applied = []
    for override in overrides:
        key = override_key(override)
        if key in ("resume", "env", "algo") or key.startswith("hydra"):
            continue
        if override.startswith("~") or "=" not in override:
            raise ConfigError(
                f"{override!r} cannot be applied when resuming: give key=value overrides only"
            )
        missing = object()
        value = OmegaConf.select(cfg, key, default=missing)
        if value is missing:
            raise ConfigError(
                f"{override!r} cannot be applied when resuming: only keys of the run's config "
                "(`python -m rl4eng.train --cfg job` lists them) can change"
            )
        if OmegaConf.is_config(value):
            value = OmegaConf.to_container(value, resolve=True)
        if key == "seed" and value != resumed.get("seed"):
            raise ConfigError(
                f"seed={value} cannot be applied when resuming: the seed is part of a run's "
                f"identity and this run is seed {resumed.get('seed')} (drop seed=, or train seed "
                f"{value} in a fresh run folder)"
            )
        if key.startswith(("env.", "algo.")):
            saved = OmegaConf.select(resumed, key, default=missing)
            _check_unchanged(key, value, saved, payload, _run_folder(cfg.get("resume")))
        OmegaConf.update(resumed, key, value, merge=False, force_add=True)
        applied.append(override)
    resumed.resume = cfg.get("resume")
    return resumed, applied


def _check_unchanged(
    key: str, value: Any, saved: Any, payload: dict[str, Any], run: str | Path | None
) -> None:
    """Refuse an override of ``env.*`` or ``algo.*`` that changes what the run was trained with.

    A resume goes on with the agent as it was trained: the config it records must be the one
    that trained it. ``algo.total_frames`` may grow (a run goes on for longer), never below the
    frames already trained.
    """
    if OmegaConf.is_config(saved):
        saved = OmegaConf.to_container(saved, resolve=True)
    if value == saved:
        return
    frames = int(payload["train"]["frames"])
    algo = payload["config"]["algo"]["name"]
    if key == "algo.total_frames":
        if value >= frames:
            return
        raise ConfigError(
            f"algo.total_frames={value} cannot be applied when resuming: the run has trained "
            f"{frames:,} frames already (give algo.total_frames >= {frames}, or train a fresh run)"
        )
    if key.startswith("env."):
        raise ConfigError(
            f"{key}={value} cannot be applied when resuming: the run trains on {key}={saved}, "
            "and a resume goes on with the plant it trained on; judge its agent on the changed "
            f"plant with `python -m rl4eng.evaluate checkpoint={run or 'RUN'} {key}={value}`, or "
            "train a "
            "fresh run"
        )
    raise ConfigError(
        f"{key}={value} does not fit algo={algo}'s checkpoint, trained with {key}={saved}: a "
        f"resume goes on with what was trained (drop {key}=, or train a fresh run)"
    )


def _run_folder(resume: str | None) -> Path | None:
    if resume is None:
        return None
    path = Path(resume)
    return path.parent if path.suffix == ".pt" else path


def finished_results(folder: str | Path) -> dict[str, Any] | None:
    """The results of the finished run in ``folder``, or ``None`` if it did not finish.

    A run finished when its ``results.json`` is whole (JSON holding the policies' results) and
    no failure record is beside it; an unreadable one (a corrupt copy, a hand edit) is not a
    result: the run's final evaluation can be made again from its complete checkpoint.
    """
    folder = Path(folder)
    path = folder / "results.json"
    if not path.is_file() or (folder / "failed.json").exists():
        return None
    try:
        results = json.loads(path.read_text())
    except (ValueError, OSError):  # JSONDecodeError, a bad encoding, unreadable
        return None
    if not isinstance(results, dict) or not isinstance(results.get("policies"), dict):
        return None
    return results


def refuse_a_finished_run(resume: str | Path) -> None:
    """Raise :class:`ConfigError` if the run ``resume=`` names finished: it is never rewritten."""
    checkpoint = resolve_checkpoint(resume)
    folder = checkpoint.parent
    if finished_results(folder) is None:
        return
    raise ConfigError(
        f"resume={resume}: the run of {checkpoint} is finished (its results.json is written), "
        "and a finished run is never rewritten: judge its agent on a changed plant with "
        f"`python -m rl4eng.evaluate checkpoint={folder} env.<param>=...`, or train a fresh run"
    )


def prepare_resume(args: list[str]) -> list[str]:
    """``rl4eng.train resume=PATH``: the command line Hydra runs (see :func:`run_hydra`).

    Reads the checkpoint (a missing, corrupt or unsafe file is a :class:`ConfigError`), checks
    that ``env=``/``algo=`` on the command line, if given, are the checkpoint's, and adds them if
    not (the overrides then compose against the run's own algorithm), and points
    ``hydra.run.dir`` at the checkpoint's run folder (unless given). Hydra's own record of the
    resume goes to ``.hydra/resume``, so the original run's ``.hydra`` stays as it was. Without
    ``resume=``, a fresh run into a folder that holds another run is refused here.
    """
    overrides = [a for a in args if not a.startswith("-") and "=" in a]
    values = [o.split("=", 1)[1] for o in overrides if override_key(o) == "resume"]
    if not values or values[-1] in ("", "null", "None"):
        refuse_a_used_folder(args)
        return args
    if any(a in ("-m", "--multirun") for a in args):
        return prepare_sweep_resume(values[-1], overrides)
    if is_seeds_folder(values[-1]):
        refuse_links(Path(values[-1]))
        flags = [a for a in args if a.startswith("-")]
        return [*flags, *prepare_seeds_resume(values[-1], overrides)]
    if is_sweep_folder(values[-1]):
        raise ConfigError(
            f"resume={values[-1]} is a sweep (it holds multirun.yaml): continue every unfinished "
            f"job of it with `python -m rl4eng.train -m resume={values[-1]}`"
        )
    path = resolve_checkpoint(values[-1])
    refuse_links(path.parent)  # before Hydra writes .hydra/resume/ and train.log there
    check_not_in_use(path.parent)
    payload = load_checkpoint(path)
    saved = payload["config"]
    extra = []
    for group in ("env", "algo"):
        name = saved[group]["name"]
        asked = [o.split("=", 1)[1] for o in overrides if override_key(o) == group]
        if asked and asked[-1] != name:
            raise ConfigError(
                f"resume={values[-1]} is a run of env={saved['env']['name']} "
                f"algo={saved['algo']['name']}, but the command line asks for "
                f"{group}={asked[-1]}: drop {group}=... or resume a checkpoint of "
                f"{group}={asked[-1]}"
            )
        if not asked:
            extra.append(f"{group}={name}")
    if not any(override_key(o) == "hydra.run.dir" for o in overrides):
        extra.append(f"hydra.run.dir={_quote(path.parent)}")
    if not any(override_key(o) == "hydra.output_subdir" for o in overrides):
        extra.append("hydra.output_subdir=.hydra/resume")
    return [*args, *extra]


def is_sweep_folder(path: str | Path) -> bool:
    """Whether ``path`` is the folder of a sweep (``-m``): Hydra's ``multirun.yaml`` is there."""
    return (Path(path) / "multirun.yaml").is_file()


def _quote(path: Path) -> str:
    text = str(path.resolve()).replace("\\", "\\\\").replace("'", "\\'")
    return f"'{text}'"


def prepare_sweep_resume(value: str, overrides: list[str]) -> list[str]:
    """``rl4eng.train -m resume=SWEEP_DIR``: the sweep's own command line, resumed job by job.

    The overrides and Hydra settings (launcher, ``n_jobs``) come from the sweep's
    ``multirun.yaml``; ``hydra.*`` overrides given here apply on top (``hydra.launcher.n_jobs=8``).
    The jobs expand to the same folders, and each one (see :func:`sweep_job`) is skipped if it
    finished, resumes from its checkpoint if it has one, and starts afresh otherwise.
    """
    sweep = Path(value)
    if not is_sweep_folder(sweep):
        raise ConfigError(
            f"-m resume={value} continues a sweep, but {value} holds no multirun.yaml: give the "
            "sweep's folder (outputs/multirun/<date>_<time>), or resume one run without -m"
        )
    refuse_links(sweep, jobs=True)
    saved = OmegaConf.load(sweep / "multirun.yaml")
    sweeper = OmegaConf.select(saved, "hydra.runtime.choices", default={}).get("hydra/sweeper")
    if sweeper not in (None, "basic"):
        raise ConfigError(
            f"-m resume={value}: a hydra/sweeper={sweeper} search draws its trials as it goes and "
            "cannot be resumed job by job; resume its runs one by one with resume=RUN_DIR"
        )
    others = [
        o
        for o in overrides
        if override_key(o) != "resume" and not override_key(o).startswith("hydra")
    ]
    if others:
        raise ConfigError(
            f"-m resume={value} continues the sweep with its own overrides: drop "
            f"{' '.join(others)} (hydra.* settings such as hydra.launcher.n_jobs may be given)"
        )
    task = OmegaConf.select(saved, "hydra.overrides.task", default=[]) or []
    task = [str(o) for o in task if override_key(str(o)) != "resume"]
    settings = OmegaConf.select(saved, "hydra.overrides.hydra", default=[]) or []
    dropped = ("hydra.sweep.dir", "hydra.mode", "hydra.output_subdir")
    settings = [str(o) for o in settings if override_key(str(o)) not in dropped]
    given = [o for o in overrides if override_key(o).startswith("hydra")]
    folder = _quote(sweep)
    # Hydra's records of the resume go to .hydra/resume in each job's folder; the originals stay.
    return [
        "-m",
        *task,
        f"resume={folder}",
        *settings,
        *given,
        f"hydra.sweep.dir={folder}",
        "hydra.output_subdir=.hydra/resume",
    ]


def sweep_job(cfg: DictConfig) -> tuple[DictConfig, dict[str, Any] | None]:
    """A job of ``-m resume=SWEEP_DIR``: its own folder says what is left to do.

    Returns the config to run (``resume`` pointing at the job's checkpoint, or ``None`` for a
    fresh start) and, for a job that had finished, its results (nothing is run again).
    """
    folder = run_dir()
    cfg = cfg.copy()
    cfg.resume, finished = continuation(folder)
    if finished is not None:
        print(f"resume: {folder} finished before: skipped")
    return cfg, finished


def continuation(folder: Path) -> tuple[str | None, dict[str, Any] | None]:
    """What is left to do in the run folder of a job (of a sweep or a seeds run) continued.

    Returns ``(resume, finished)``: a finished run's results (nothing is run again); else the
    folder to resume from, when it holds a checkpoint (stopped at one, or finished with a
    results.json that cannot be read: the checkpoint is complete, so its resume makes the final
    evaluation and write again); else ``None``: a run started but killed before its first
    checkpoint (or never started) starts afresh, and what the attempt left is dropped, so that
    its logs hold this run's rows only.
    """
    finished = finished_results(folder)
    if finished is not None:
        return None, finished
    if (folder / CHECKPOINT_NAME).is_file():
        return str(folder), None
    for name in RUN_FILES:
        path = folder / name
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink(missing_ok=True)
    return None, None


def kept_override(override: str) -> bool:
    """Whether a seeds run records ``override`` (not ``resume=`` nor a ``hydra.*`` setting)."""
    key = override_key(override)
    return key != "resume" and not key.startswith("hydra")


def prepare_seeds_resume(value: str, overrides: list[str]) -> list[str]:
    """``rl4eng.train resume=RUN`` of a seeds run: its own command line, continued in ``RUN``."""
    folder = Path(value)
    record = json.loads((folder / SEEDS_FILE).read_text())
    others = [o for o in overrides if kept_override(o)]
    if others:
        raise ConfigError(
            f"resume={value} continues the seeds run with its own overrides: drop "
            f"{' '.join(others)} (hydra.* settings may be given)"
        )
    given = [o for o in overrides if override_key(o).startswith("hydra")]
    return [
        *record["overrides"],
        *given,
        f"hydra.run.dir={_quote(folder)}",
        "hydra.output_subdir=.hydra/resume",
    ]
