"""``python -m rl4eng.train env=battery algo=dqn``: train, then compare with baselines and optimum.

Reads top to bottom: build the envs, build the agent, evaluate the baselines once, train, run the
final paired comparison, write ``results.json``, ``comparison.md`` and the plots into the run
folder. Works as a plain import too::

    from rl4eng.train import run
    results = run(cfg)            # cfg: a composed rl4eng config (see conf/config.yaml)

Interrupting and resuming: SIGINT (Ctrl-C) or SIGTERM during training ends the current batch,
writes ``checkpoint.pt`` and exits with status 130 or 143 and the command that resumes::

    python -m rl4eng.train resume=RUN_DIR            # or resume=RUN_DIR/checkpoint.pt

which goes on with the checkpoint's config (overrides on the same command line apply on top) in
the same run folder, to the same results as a run that was never stopped.
"""

from __future__ import annotations

if __name__ == "__main__":  # the command: before the 3 s of imports, Ctrl-C exits in one line
    from rl4eng._startup import exit_quietly_on_interrupt

    exit_quietly_on_interrupt()

import contextlib
import os
import random
import shutil
import signal
import sys
import time
import traceback
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.checkpoint import StopOnSignal

try:
    import fcntl
except ImportError:  # Windows: no advisory locks; the used-folder check still applies
    fcntl = None

from rl4eng.agents import AGENTS, Agent, build_agent
from rl4eng.checkpoint import (
    CHECKPOINT_NAME,
    checkpoint_in_use,
    load_checkpoint,
    resolve_checkpoint,
    restore_agent,
    save_checkpoint,
)
from rl4eng.cli import (
    ConfigError,
    disk_full_message,
    register_preparer,
    register_validator,
    run_dir,
    run_hydra,
    task_overrides,
)
from rl4eng.config import LOGGER_BACKENDS
from rl4eng.evaluate import (
    agent_result_name,
    check_start,
    comparison_table,
    evaluate,
    figure_options,
    reference_policies,
    write_json,
    write_outputs,
)
from rl4eng.io import atomic_write
from rl4eng.launcher import WORKER_ENV
from rl4eng.logs import CSV_HEADER, csv_logger
from rl4eng.plants import build_env, plant_of
from rl4eng.seeding import derive_seed
from rl4eng.trainer import NonFiniteError, TrainingInterrupted, TrainState, train

__all__ = ["main", "prepare_resume", "rebuild_agent", "resumed_config", "run", "validate"]


def validate(cfg: DictConfig) -> None:
    """Raise :class:`ConfigError` for values that cannot work (before any work starts).

    With ``resume`` set, the config checked is the one the run will continue with: the
    checkpoint's, with the command line's overrides on top (:func:`resumed_config`).
    """
    payload = None
    if cfg.get("resume") is not None and is_sweep_folder(cfg.resume):
        cfg = cfg.copy()
        cfg.resume = None  # -m resume=SWEEP_DIR: each job resumes from its own folder
    if cfg.get("resume") is not None:
        payload = load_checkpoint(cfg.resume)
        with checkpoint_in_use(resolve_checkpoint(cfg.resume)):  # a hand-edited saved config
            cfg, _ = resumed_config(payload, cfg, task_overrides())
            _validate_values(cfg)
    else:
        _validate_values(cfg)
    if not any(a in ("-m", "--multirun") for a in sys.argv[1:]):
        # A bad env parameter of a single run fails here, before Hydra makes the run folder. In
        # a sweep it is the failure of the jobs with that value (each records it), and the
        # other jobs go on.
        build_env(env_config_for(cfg), batch_size=1)
    if payload is not None:
        # A checkpoint that does not fit the config (resume=RUN 'algo.hidden=[64,64]'), or was
        # edited by hand, is refused here: before Hydra or the run change anything in its folder.
        with checkpoint_in_use(resolve_checkpoint(cfg.resume)):
            agent, train_env = build_agent(cfg, env_config_for(cfg), device=cfg.device)
            _restore(agent, payload, train_env.name, quiet=True)


def _validate_values(cfg: DictConfig) -> None:
    algo = cfg.algo
    checks = [
        (algo.total_frames > 0, "algo.total_frames", algo.total_frames, "> 0"),
        (algo.num_envs > 0, "algo.num_envs", algo.num_envs, "> 0"),
        (algo.steps_per_batch > 0, "algo.steps_per_batch", algo.steps_per_batch, "> 0"),
        (0.0 <= algo.gamma <= 1.0, "algo.gamma", algo.gamma, "in [0, 1]"),
        (algo.eval_interval >= 0, "algo.eval_interval", algo.eval_interval, ">= 0"),
        (algo.max_grad_norm >= 0, "algo.max_grad_norm", algo.max_grad_norm, ">= 0"),
        (cfg.eval.episodes > 0, "eval.episodes", cfg.eval.episodes, "> 0"),
        (
            cfg.periodic_eval_episodes > 0,
            "periodic_eval_episodes",
            cfg.periodic_eval_episodes,
            "> 0",
        ),
        (cfg.checkpoint_interval >= 0, "checkpoint_interval", cfg.checkpoint_interval, ">= 0"),
        (cfg.threads > 0, "threads", cfg.threads, "> 0"),
        (cfg.seed >= 0, "seed", cfg.seed, ">= 0"),
        (cfg.tune_seed >= 0, "tune_seed", cfg.tune_seed, ">= 0"),
        (cfg.eval.seed >= 0, "eval.seed", cfg.eval.seed, ">= 0"),
    ]
    for key in ("clip_epsilon", "target_update_interval"):
        if key in algo:
            checks.append((algo[key] > 0, f"algo.{key}", algo[key], "> 0"))
    for key in ("entropy_coeff", "critic_coeff", "learning_starts", "epsilon_decay_frames"):
        if key in algo:
            checks.append((algo[key] >= 0, f"algo.{key}", algo[key], ">= 0"))
    if "hidden" in algo:
        sizes = list(algo.hidden)
        checks.append(
            (all(h > 0 for h in sizes), "algo.hidden", sizes, "a list of layer sizes > 0")
        )
    for key, allowed in _ALGO_CHOICES.items():
        if key in algo and algo[key] not in allowed:
            checks.append((False, f"algo.{key}", repr(algo[key]), f"one of {', '.join(allowed)}"))
    for key in ("lr", "lr_end", "alpha", "alpha_end"):
        if key in algo:
            checks.append((algo[key] > 0, f"algo.{key}", algo[key], "> 0"))
    for key in ("batch_size", "buffer_size", "minibatch_size", "epochs", "updates_per_batch"):
        if key in algo:
            checks.append((algo[key] > 0, f"algo.{key}", algo[key], "> 0"))
    for key in ("epsilon", "epsilon_end", "gae_lambda", "tau"):
        if key in algo:
            checks.append((0.0 <= algo[key] <= 1.0, f"algo.{key}", algo[key], "in [0, 1]"))
    for ok, key, value, rule in checks:
        if not ok:
            raise ConfigError(f"{key}={value} is invalid: it must be {rule}")
    if cfg.logger.backend not in LOGGER_BACKENDS:
        raise ConfigError(
            f"logger.backend={cfg.logger.backend!r} is invalid: choose one of {', '.join(LOGGER_BACKENDS)}"
        )
    if cfg.device not in ("cpu", "cuda") and not str(cfg.device).startswith("cuda:"):
        raise ConfigError(f"device={cfg.device!r} is invalid: choose cpu or cuda")
    if str(cfg.device).startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError("device=cuda was asked for but no CUDA device is visible: use device=cpu")
    start = figure_options(cfg)["start"]
    if start:  # (a bad env parameter itself is the job's failure, as it always was)
        check_start(build_env(env_config_for(cfg), batch_size=1), start)
    else:
        _ = env_config_for(cfg)


#: string settings of the algorithms and the values they accept (checked before any work).
_ALGO_CHOICES = {"loss_function": ("l2", "l1", "smooth_l1"), "target_update": ("soft", "hard")}


# ---------------------------------------------------------------------------------------- resume
def _key(override: str) -> str:
    return override.split("=", 1)[0].lstrip("+~")


def resumed_config(
    payload: dict[str, Any], cfg: DictConfig, overrides: list[str]
) -> tuple[DictConfig, list[str]]:
    """The config a resumed run continues with, and the overrides applied on top.

    The base is the checkpoint's config (what the run was started with), so ``resume=RUN_DIR``
    alone continues the same run. Each ``key=value`` of ``overrides`` (the resume command line)
    takes its value from ``cfg``, the config Hydra composed (and type-checked) from that same
    command line. The group choices ``env=``/``algo=`` must name the checkpoint's own (checked by
    :func:`prepare_resume`) and ``hydra...`` overrides configure Hydra, so neither is applied.
    """
    resumed = OmegaConf.create(payload["config"])
    applied = []
    for override in overrides:
        key = _key(override)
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
        OmegaConf.update(resumed, key, value, merge=False, force_add=True)
        applied.append(override)
    resumed.resume = cfg.get("resume")
    return resumed, applied


def prepare_resume(args: list[str]) -> list[str]:
    """``rl4eng.train resume=PATH``: the command line Hydra runs (see :func:`run_hydra`).

    Reads the checkpoint (a missing, corrupt or unsafe file is a :class:`ConfigError`), checks
    that ``env=``/``algo=`` on the command line, if given, are the checkpoint's, and adds them if
    not (the overrides then compose against the run's own algorithm), and points
    ``hydra.run.dir`` at the checkpoint's run folder (unless given). Hydra's own record of the
    resume goes to ``.hydra/resume``, so the original run's ``.hydra`` stays as it was.
    """
    overrides = [a for a in args if not a.startswith("-") and "=" in a]
    values = [o.split("=", 1)[1] for o in overrides if _key(o) == "resume"]
    if not values or values[-1] in ("", "null", "None"):
        _refuse_a_used_folder(args)
        return args
    if any(a in ("-m", "--multirun") for a in args):
        return prepare_sweep_resume(values[-1], overrides)
    if is_sweep_folder(values[-1]):
        raise ConfigError(
            f"resume={values[-1]} is a sweep (it holds multirun.yaml): continue every unfinished "
            f"job of it with `python -m rl4eng.train -m resume={values[-1]}`"
        )
    path = resolve_checkpoint(values[-1])
    check_not_in_use(path.parent)
    payload = load_checkpoint(path)
    saved = payload["config"]
    extra = []
    for group in ("env", "algo"):
        name = saved[group]["name"]
        asked = [o.split("=", 1)[1] for o in overrides if _key(o) == group]
        if asked and asked[-1] != name:
            raise ConfigError(
                f"resume={values[-1]} is a run of env={saved['env']['name']} "
                f"algo={saved['algo']['name']}, but the command line asks for "
                f"{group}={asked[-1]}: drop {group}=... or resume a checkpoint of "
                f"{group}={asked[-1]}"
            )
        if not asked:
            extra.append(f"{group}={name}")
    if not any(_key(o) == "hydra.run.dir" for o in overrides):
        folder = str(path.parent.resolve()).replace("\\", "\\\\").replace("'", "\\'")
        extra.append(f"hydra.run.dir='{folder}'")
    if not any(_key(o) == "hydra.output_subdir" for o in overrides):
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
    The jobs expand to the same folders, and each one (see :func:`_sweep_job`) is skipped if it
    finished, resumes from its checkpoint if it has one, and starts afresh otherwise.
    """
    sweep = Path(value)
    if not is_sweep_folder(sweep):
        raise ConfigError(
            f"-m resume={value} continues a sweep, but {value} holds no multirun.yaml: give the "
            "sweep's folder (outputs/multirun/<date>_<time>), or resume one run without -m"
        )
    saved = OmegaConf.load(sweep / "multirun.yaml")
    sweeper = OmegaConf.select(saved, "hydra.runtime.choices", default={}).get("hydra/sweeper")
    if sweeper not in (None, "basic"):
        raise ConfigError(
            f"-m resume={value}: a hydra/sweeper={sweeper} search draws its trials as it goes and "
            "cannot be resumed job by job; resume its runs one by one with resume=RUN_DIR"
        )
    others = [o for o in overrides if _key(o) != "resume" and not _key(o).startswith("hydra")]
    if others:
        raise ConfigError(
            f"-m resume={value} continues the sweep with its own overrides: drop "
            f"{' '.join(others)} (hydra.* settings such as hydra.launcher.n_jobs may be given)"
        )
    task = OmegaConf.select(saved, "hydra.overrides.task", default=[]) or []
    task = [str(o) for o in task if _key(str(o)) != "resume"]
    settings = OmegaConf.select(saved, "hydra.overrides.hydra", default=[]) or []
    dropped = ("hydra.sweep.dir", "hydra.mode", "hydra.output_subdir")
    settings = [str(o) for o in settings if _key(str(o)) not in dropped]
    given = [o for o in overrides if _key(o).startswith("hydra")]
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


def _sweep_job(cfg: DictConfig) -> tuple[DictConfig, dict[str, Any] | None]:
    """A job of ``-m resume=SWEEP_DIR``: its own folder says what is left to do.

    Returns the config to run (``resume`` pointing at the job's checkpoint, or ``None`` for a
    fresh start) and, for a job that had finished, its results (nothing is run again).
    """
    import json

    folder = run_dir()
    cfg = cfg.copy()
    if (folder / "results.json").is_file() and not (folder / "failed.json").exists():
        print(f"resume: {folder} finished before: skipped")
        return cfg, json.loads((folder / "results.json").read_text())
    if (folder / CHECKPOINT_NAME).is_file():
        cfg.resume = str(folder)
        return cfg, None
    # Started but killed before its first checkpoint (or never started): start it afresh, and
    # drop what the attempt left, so that its logs hold this run's rows only.
    for name in RUN_FILES:
        path = folder / name
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink(missing_ok=True)
    cfg.resume = None
    return cfg, None


def _literal_dir(args: list[str], key: str) -> Path | None:
    """The folder ``key=`` names on the command line, if it is given without interpolations."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    given = [o for o in args if not o.startswith("-") and _key(o) == key]
    if not given:
        return None
    try:
        value = OverridesParser.create().parse_overrides(given[-1:])[0].value()
    except Exception:  # a syntax error: the pre-flight names it
        return None
    if not isinstance(value, str) or "${" in value:
        return None
    return Path(value)


def _refuse_a_used_folder(args: list[str]) -> None:
    """A fresh run (or sweep) into a folder that holds another one: refused before Hydra starts.

    Hydra writes ``.hydra/`` into the run folder before the run itself can look, so a folder
    named on the command line is checked here; :func:`claim_folder` checks again (and locks).
    """
    if any(a in ("-m", "--multirun") for a in args):
        sweep = _literal_dir(args, "hydra.sweep.dir")
        if sweep is not None and (sweep / "multirun.yaml").is_file():
            raise ConfigError(
                f"hydra.sweep.dir={sweep} holds another sweep (multirun.yaml); a new one would mix "
                f"with it: continue it with `python -m rl4eng.train -m resume={sweep}`, or give "
                "a fresh hydra.sweep.dir"
            )
        return
    folder = _literal_dir(args, "hydra.run.dir")
    if folder is not None:
        error = used_folder_error(folder)
        if error is not None:
            raise error
        check_not_in_use(folder)


def _truncate_csv_logs(out_dir: Path, frames: int) -> None:
    """Drop the CSV metric rows logged after ``frames`` (and the final ones): resume appends.

    A run killed after its last checkpoint logged rows the resumed run logs again; without this
    they would appear twice. Rows are ``step,value`` under the header ``CSV_HEADER``, which is
    kept; a half-written row is dropped too.
    """
    root = out_dir / "logs" / "scalars"
    if not root.is_dir():
        return
    for path in sorted(root.rglob("*.csv")):
        final = path.parent.name == "final"
        lines = path.read_text().splitlines(keepends=True)
        kept = []
        for i, line in enumerate(lines):
            if i == 0 and line.rstrip("\r\n") == CSV_HEADER:
                kept.append(line)
                continue
            step, _, value = line.partition(",")
            try:
                keep = line.endswith("\n") and int(step) <= frames and not final
                float(value)
            except ValueError:
                keep = False
            if keep:
                kept.append(line)
        if len(kept) != len(lines):
            atomic_write(path, "".join(kept))


def env_config_for(cfg: DictConfig) -> DictConfig:
    """The env config the algorithm will train on (discrete flow rates for DQN/Q-learning).

    An algorithm that needs discrete actions on a plant with an ``action_mode`` gets the discrete
    mode automatically; the switch is printed and saved with the run's config. If the user asked
    for continuous actions explicitly, that cannot work, and is an error.
    """
    agent_cls, _ = AGENTS[cfg.algo.name]
    env_cfg = cfg.env
    if agent_cls.needs_discrete_actions and env_cfg.get("action_mode") == "continuous":
        if _explicit_override("env.action_mode"):
            raise ConfigError(
                f"algo={cfg.algo.name} needs discrete actions but env.action_mode=continuous was "
                f"asked for: use env.action_mode=discrete or algo=ppo"
            )
        env_cfg = env_cfg.copy()
        env_cfg.action_mode = "discrete"
    return env_cfg


def _explicit_override(key: str) -> bool:
    # Under Hydra (or its pre-flight): the command line's overrides; a plain import has none.
    return any(_key(o) == key for o in task_overrides())


def seed_everything(seed: int) -> None:
    """Seed the global generators the TorchRL modules draw from (exploration, buffer sampling)."""
    stream = derive_seed(seed, "global")
    torch.manual_seed(stream)
    np.random.seed(stream % (2**32))  # noqa: NPY002 (third-party code may draw from it)
    random.seed(stream)


def make_logger(cfg: DictConfig, out_dir: Path, run_name: str, *, resumed_at: int | None = None):
    """A TorchRL logger writing into the run folder (``None`` for ``logger.backend=none``).

    ``resumed_at``: the checkpoint frame a resumed run continues from. The CSV logs are trimmed
    to it before (``_truncate_csv_logs``); TensorBoard is told to hide the stopped attempt's
    events after it (``purge_step``).
    """
    backend = cfg.backend
    if backend == "none":
        return None
    if backend == "csv":
        return csv_logger(out_dir)
    extra = {"tensorboard": "tensorboard", "wandb": "wandb"}[backend]
    try:
        __import__("tensorboard" if backend == "tensorboard" else "wandb")
    except ImportError:
        raise ConfigError(
            f"logger={backend} needs the {extra} package: pip install -e '.[{extra}]'"
        ) from None
    if backend == "tensorboard":
        from torchrl.record.loggers import TensorboardLogger

        class ResumableTensorboardLogger(TensorboardLogger):
            # Workaround: TorchRL 0.15's TensorboardLogger builds its SummaryWriter without
            # purge_step. With purge_step = checkpoint frame + 1, TensorBoard hides every event
            # at a later step written by the attempt that stopped (a SIGKILL, a node failure),
            # so a resumed run's curves have each step once.
            def _create_experiment(self):
                from torch.utils.tensorboard import SummaryWriter

                purge = None if resumed_at is None else resumed_at + 1
                return SummaryWriter(
                    log_dir=os.path.join(self.log_dir, self.exp_name), purge_step=purge
                )

        return ResumableTensorboardLogger(exp_name="tensorboard", log_dir=str(out_dir))
    from torchrl.record.loggers import WandbLogger

    return WandbLogger(
        exp_name=run_name,
        save_dir=str(out_dir),
        project=cfg.project,
        offline=cfg.wandb_mode != "online",
    )


def rebuild_agent(run_cfg: DictConfig, payload: dict[str, Any], *, device: str):
    """Rebuild a saved agent (and a batch-1 env of its plant) from a checkpoint payload."""
    env_cfg = OmegaConf.create(payload["env_config"])
    agent, _ = build_agent(run_cfg, env_cfg, device=device)
    restore_agent(agent, payload)
    return agent, build_env(env_cfg, batch_size=1, device=device)


def run(cfg: DictConfig, out_dir: str | Path | None = None) -> dict[str, Any]:
    """Train the agent of ``cfg`` and write the paired comparison into ``out_dir``.

    With ``cfg.resume`` (a checkpoint or its run folder) the run continues from the checkpoint,
    with the checkpoint's config (and, under Hydra, the command line's overrides on top), in the
    checkpoint's folder unless ``out_dir`` says otherwise.

    Returns the ``results.json`` content.

    Raises:
        TrainingInterrupted: SIGINT/SIGTERM arrived; its ``checkpoint`` (``None`` if training
            had not started) and ``frames`` say where the run can resume from.
        NonFiniteError: training produced a NaN or infinity (the last good checkpoint is kept).
        ConfigError: a value that cannot work, a checkpoint that does not fit, or a run folder
            that another process is writing or that holds another run (see :func:`claim_folder`).
    """
    folder = _Claim()
    with contextlib.ExitStack() as stack:
        try:
            return _run(cfg, out_dir, stack, folder)
        except Exception as exc:
            if folder.held_a_run and not folder.writing:
                # The folder holds a run (another process's, or the one being resumed) that this
                # attempt never started to change: no failure record may go into it.
                exc.keep_folder = True
            raise


def _run(cfg: DictConfig, out_dir, stack: contextlib.ExitStack, folder: _Claim) -> dict[str, Any]:
    wall_start = time.perf_counter()
    payload = None
    if cfg.get("resume") is not None and is_sweep_folder(cfg.resume):
        cfg, finished = _sweep_job(cfg)
        if finished is not None:
            return finished
    if cfg.get("resume") is not None:
        payload = load_checkpoint(cfg.resume)
        cfg, applied = resumed_config(payload, cfg, task_overrides())
        done = int(payload["train"]["frames"])
        print(
            f"resume: continuing {resolve_checkpoint(cfg.resume)} from frame {done:,} of "
            f"{int(cfg.algo.total_frames):,} with its saved config"
            + (f"; overrides on top: {' '.join(applied)}" if applied else " (no overrides)")
        )
    _validate_values(cfg)
    if out_dir is None:
        try:
            out_dir = run_dir()
        except ValueError:  # a plain import: a resumed run stays in its folder
            if payload is None:
                raise
            out_dir = resolve_checkpoint(cfg.resume).parent
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    claim_folder(out_dir, stack, folder, resuming=payload is not None)
    checkpoint_path = out_dir / CHECKPOINT_NAME
    device = cfg.device
    torch.set_num_threads(cfg.threads)
    seed_everything(cfg.seed)

    # SIGINT/SIGTERM: inside the training loop, a stop request handled at the end of the batch
    # (checkpoint, then TrainingInterrupted); anywhere else, an immediate TrainingInterrupted.
    in_loop = False
    saved_frames: list[int] = [] if payload is None else [int(payload["train"]["frames"])]

    def interrupt_now(name: str) -> None:
        if not in_loop:
            raise _interrupted(name, saved_frames, cfg.algo.total_frames, checkpoint_path)

    with StopOnSignal(on_request=interrupt_now) as stop:
        # Create the envs
        env_cfg = env_config_for(cfg)
        if env_cfg is not cfg.env:
            print(
                f"note: algo={cfg.algo.name} needs discrete actions: training on "
                f"env.action_mode=discrete (flow rates {list(env_cfg.flow_rates)})"
            )
        agent, train_env = build_agent(cfg, env_cfg, device=device)
        # The plant may judge on other draws than it trains on (a held-out split of its data).
        plant = plant_of(train_env)
        train_params = OmegaConf.to_container(env_cfg, resolve=True)
        eval_env = build_env(
            plant.eval_params(train_params, "periodic"), batch_size=1, device=device
        )
        final_params = plant.eval_params(train_params, "final")
        final_env = build_env(final_params, batch_size=1, device=device)
        resolved = OmegaConf.to_container(cfg, resolve=True)
        resolved["env"] = OmegaConf.to_container(env_cfg, resolve=True)
        state = None
        if payload is not None:
            state = _restore(agent, payload, eval_env.name)

        # Everything is checked: only now does this run change anything in its folder.
        folder.writing = True
        # Whatever an earlier attempt in this folder left: results only exist for a finished
        # run, and a failure record only for a failed one.
        for name in ("results.json", "failed.json"):
            (out_dir / name).unlink(missing_ok=True)
        if payload is not None:
            for stale in out_dir.glob(f".{CHECKPOINT_NAME}.*.tmp"):  # a save killed mid-write
                stale.unlink(missing_ok=True)
            _truncate_csv_logs(out_dir, int(payload["train"]["frames"]))
        _write_text(out_dir / "config.yaml", OmegaConf.to_yaml(resolved))

        # Baselines and optimum: once, on the periodic evaluation starts
        references = reference_policies(eval_env, tune_seed=cfg.tune_seed)
        periodic = evaluate(
            references, eval_env, cfg.periodic_eval_episodes, cfg.eval.seed, stream="validation"
        )
        reference_returns = {
            n: float(r.returns.double().mean()) for n, r in periodic.results.items()
        }

        # Create the logger
        logger = make_logger(
            cfg.logger,
            out_dir,
            f"{eval_env.name}_{agent.name}_seed{cfg.seed}",
            resumed_at=None if payload is None else int(payload["train"]["frames"]),
        )

        def checkpoint(state: TrainState) -> None:
            save_checkpoint(
                checkpoint_path,
                {
                    "format": CHECKPOINT_FORMAT,
                    "agent": agent.state_dict(),
                    "extra": agent.extra_state(),
                    "train": state.to_dict(),
                    "loop": state.loop,
                    "history": state.history,
                    "config": OmegaConf.to_container(cfg, resolve=True),
                    "env_config": OmegaConf.to_container(env_cfg, resolve=True),
                    "env": eval_env.name,
                    "algo": agent.name,
                },
            )
            saved_frames.append(state.frames)
            # What was logged up to the checkpoint is on disk with it (CSV writes at once;
            # TensorBoard's writer queues events).
            flush = getattr(getattr(logger, "experiment", None), "flush", None)
            if cfg.logger.backend == "tensorboard" and callable(flush):
                flush()

        # Train
        algo = cfg.algo
        in_loop = True
        try:
            state = train(
                agent,
                train_env,
                eval_env,
                total_frames=algo.total_frames,
                eval_interval=algo.eval_interval,
                eval_seed=cfg.eval.seed,
                periodic_episodes=cfg.periodic_eval_episodes,
                reference_returns=reference_returns,
                logger=logger,
                state=state,
                checkpoint_interval=cfg.checkpoint_interval or algo.eval_interval,
                on_checkpoint=checkpoint,
                progress=cfg.progress,
                stop=stop,
            )
        except TrainingInterrupted as exc:
            raise _interrupted(
                exc.signal_name, saved_frames, exc.total_frames, checkpoint_path
            ) from None
        except NonFiniteError as exc:
            kept = (
                f"the last good checkpoint (frame {saved_frames[-1]:,}) is kept in "
                f"{checkpoint_path}"
                if saved_frames
                else "no checkpoint had been written yet"
            )
            raise NonFiniteError(f"{exc}: training stopped; {kept}") from None
        finally:
            in_loop = False
        if stop.requested:  # arrived during the last batch or the final checkpoint
            raise _interrupted(stop.signal_name, saved_frames, algo.total_frames, checkpoint_path)

        # Final comparison on the standard evaluation set
        if final_params != plant.eval_params(train_params, "periodic"):
            references = reference_policies(final_env, tune_seed=cfg.tune_seed)
        # Named as evaluate names it: `ppo_oracle` where it observed the hidden parameters.
        name = agent_result_name(agent.name, train_params)
        policies = {**references, name: agent.eval_policy}
        evaluation = evaluate(
            policies, final_env, cfg.eval.episodes, cfg.eval.seed, keep_trajectories=cfg.eval.plots
        )
        if cfg.eval.plots:
            from rl4eng.plots import plot_learning_curve

            plot_learning_curve(
                state.history,
                out_dir / "learning_curve.png",
                references=reference_returns,
                reference=plant.reference,
                name=agent.name,
                title=f"{agent.name} on {eval_env.name} (seed {cfg.seed}): periodic evaluation "
                f"on {cfg.periodic_eval_episodes} starts",
            )
        header = {
            "env": eval_env.name,
            "algo": name,
            "seed": int(cfg.seed),
            "env_params": resolved["env"],
            "eval_env_params": final_params,
            "train": {
                "frames": state.frames,
                "wall_s": state.wall_s,
                "fps": state.frames / max(state.wall_s, 1e-9),
                "episodes": len(state.episode_returns),
            },
            "history": state.history,
            "periodic_eval": {
                "episodes": cfg.periodic_eval_episodes,
                "references": reference_returns,
            },
        }
        if payload is not None:
            header["resumed_from_frame"] = int(payload["train"]["frames"])
        results = write_outputs(
            out_dir, final_env, evaluation, header, policies=policies, **figure_options(cfg)
        )
    if logger is not None:
        final = results["policies"][name]
        logger.log_scalar("final/return", final["return_mean"], step=state.frames)
        if final["score"] is not None:
            logger.log_scalar("final/score", final["score"], step=state.frames)
        # TensorBoard's writer queues events: the final ones are on disk when the run returns
        # (they were written only when the writer happened to be garbage-collected).
        flush = getattr(getattr(logger, "experiment", None), "flush", None)
        if cfg.logger.backend == "tensorboard" and callable(flush):
            flush()
    print(comparison_table(plant, results["policies"]))
    if results["optimal_note"]:
        print(results["optimal_note"].replace("**", ""))
    total = time.perf_counter() - wall_start
    print(f"run folder: {out_dir}")
    print(f"trained {state.frames:,} frames in {state.wall_s:.1f} s; whole run {total:.1f} s")
    return results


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


class _Claim:
    """What :func:`run` knows about its folder: it held a run before, it is being written."""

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


def used_folder_error(folder: Path, key: str = "hydra.run.dir") -> ConfigError | None:
    """The error for a fresh run into ``folder`` when it holds another run's files (else None)."""
    found = [name for name in RUN_FILES if (folder / name).exists()]
    if not found:
        return None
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
    out_dir: Path, stack: contextlib.ExitStack, folder: _Claim, *, resuming: bool
) -> None:
    """Lock ``out_dir`` for this process (until ``stack`` closes); a fresh run wants it unused.

    The lock is ``fcntl.flock`` on :data:`LOCK_NAME` (released by the kernel when the process
    ends, however it ends); taking it changes nothing in the folder.

    Raises:
        ConfigError: another process holds the lock (two runs writing one folder), or a fresh
            run's folder holds another run's files (it would append to its logs and replace
            its checkpoint and results).
    """
    error = None if resuming else used_folder_error(out_dir, _folder_key())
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
        error = None if resuming else used_folder_error(out_dir, _folder_key())
    folder.held_a_run = resuming or error is not None
    if error is not None:
        raise error


#: version of the checkpoint payload (2: with the loop state of an exact resume).
CHECKPOINT_FORMAT = 2


def _restore(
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


def _interrupted(
    signal_name: str, saved_frames: list[int], total_frames: int, checkpoint: Path
) -> TrainingInterrupted:
    """A :class:`TrainingInterrupted` that says where the run stands and how to resume."""
    frames = saved_frames[-1] if saved_frames else 0
    return TrainingInterrupted(
        signal_name, frames, int(total_frames), checkpoint if saved_frames else None
    )


def _write_text(path: Path, text: str) -> None:
    """Write ``text`` atomically (a unique temporary file in the same folder, then rename)."""
    atomic_write(path, text)


def _exit_interrupted(exc: TrainingInterrupted, sweep: Path | None = None) -> None:
    """Where the run stands, how to resume it, and exit status 128 + the signal number.

    A job of a sweep (``sweep``: its folder) says where it stopped; the command that resumes is
    the sweep's, printed once by rl4eng's launcher (or here, for jobs run one after another).
    """
    if sweep is not None:
        where = "before training started" if exc.checkpoint is None else f"at frame {exc.frames:,}"
        saved = "" if exc.checkpoint is None else f": checkpoint saved in {exc.checkpoint}"
        print(f"rl4eng: a job interrupted by {exc.signal_name} {where}{saved}", file=sys.stderr)
        if not os.environ.get(WORKER_ENV):
            print(
                f"rl4eng: resume the sweep with: python -m rl4eng.train -m resume={sweep}",
                file=sys.stderr,
            )
    elif exc.checkpoint is None:
        print(
            f"rl4eng: interrupted by {exc.signal_name} before training started: nothing to resume",
            file=sys.stderr,
        )
    else:
        folder = exc.checkpoint.parent
        where = (
            f"at frame {exc.frames:,} of {exc.total_frames:,}"
            if exc.frames < exc.total_frames
            else f"after training ({exc.frames:,} frames), before the final evaluation"
        )
        print(
            f"rl4eng: interrupted by {exc.signal_name} {where}: checkpoint saved in "
            f"{exc.checkpoint}\nrl4eng: resume with: python -m rl4eng.train resume={folder}",
            file=sys.stderr,
        )
    try:
        number = int(signal.Signals[exc.signal_name])
    except KeyError:
        number = int(signal.SIGINT)
    sys.exit(128 + number)


def _train_job(cfg: DictConfig) -> float | None:
    """One Hydra job: :func:`run`, returning its validation score (what a sweeper maximises).

    A job that raises leaves ``failed.json`` (the error, its traceback, the job's overrides) in its
    run folder, and never a ``results.json``. Under multirun (``-m``) it then returns ``None``, so
    the launcher goes on with the other jobs and an Optuna sweep records a failed trial; a single
    run ends with a one-line error and a non-zero exit status (2 for a config error). A run
    stopped by SIGINT/SIGTERM is not a failure: it says how to resume and exits with 130/143.
    """
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    try:
        results = run(cfg)
    except TrainingInterrupted as exc:
        if not HydraConfig.initialized():
            raise
        hydra_cfg = HydraConfig.get()
        multirun = hydra_cfg.mode == RunMode.MULTIRUN
        _exit_interrupted(exc, Path(hydra_cfg.sweep.dir).absolute() if multirun else None)
    except KeyboardInterrupt:  # a second signal while the first was being handled
        print("rl4eng: interrupted twice: stopped at once", file=sys.stderr)
        sys.exit(130)
    except Exception as exc:
        if not HydraConfig.initialized():  # a plain call, outside Hydra: nowhere to record it
            raise
        hydra_cfg = HydraConfig.get()
        out_dir = Path(hydra_cfg.runtime.output_dir)
        multirun = hydra_cfg.mode == RunMode.MULTIRUN
        lines = str(exc).strip().splitlines()
        error = f"{type(exc).__name__}: {lines[0]}" if lines else type(exc).__name__
        overrides = list(hydra_cfg.overrides.task)
        full = disk_full_message(exc, out_dir)
        if full is not None:
            error = full
        if getattr(exc, "keep_folder", False) or full is not None:
            # A run (another process's, or the one being resumed) that this attempt never
            # changed: neither its results nor a failure record of this attempt go there.
            if multirun:
                print(
                    f"rl4eng: error: job #{OmegaConf.select(hydra_cfg, 'job.num')} "
                    f"({' '.join(overrides)}) failed: {error}; the other jobs go on",
                    file=sys.stderr,
                )
                from rl4eng.sweeps import SweepFailures

                SweepFailures.refused.append(out_dir.name)
                return None
            if isinstance(exc, ConfigError):
                raise
            kept = "" if full is not None else f" ({out_dir} left as it was)"
            print(f"rl4eng: error: {error}{kept}", file=sys.stderr)
            sys.exit(1)
        out_dir.mkdir(parents=True, exist_ok=True)
        # A results.json written before the failure would pass the run off as finished.
        (out_dir / "results.json").unlink(missing_ok=True)
        write_json(
            out_dir / "failed.json",
            {
                "status": "failed",
                "env": OmegaConf.select(cfg, "env.name"),
                "algo": OmegaConf.select(cfg, "algo.name"),
                "seed": OmegaConf.select(cfg, "seed"),
                "job": {
                    "num": OmegaConf.select(hydra_cfg, "job.num") if multirun else None,
                    "overrides": overrides,
                },
                "error": error,
                "error_type": type(exc).__name__,
                "message": str(exc),
                "traceback": traceback.format_exc(),
            },
        )
        where = out_dir / "failed.json"
        if multirun:
            print(
                f"rl4eng: error: job #{OmegaConf.select(hydra_cfg, 'job.num')} "
                f"({' '.join(overrides)}) failed: {error} (details in {where}); "
                "the other jobs go on",
                file=sys.stderr,
            )
            return None
        if isinstance(exc, ConfigError) or os.environ.get("HYDRA_FULL_ERROR") == "1":
            raise  # run_hydra turns a ConfigError into its one-line error (exit status 2)
        print(f"rl4eng: error: {error} (traceback in {where})", file=sys.stderr)
        sys.exit(1)
    # The objective a Hydra sweeper (Optuna) maximises: the agent's score at the last periodic
    # evaluation, on validation starts. Never the final table's evaluation starts: what a search
    # selects on must not be what the result is judged on.
    history = results.get("history") or [{}]
    return history[-1].get("eval_score")


def main() -> None:
    """Entry point of ``python -m rl4eng.train``."""
    run_hydra(_train_job, config_name="config")


register_validator("config", validate)
register_preparer("config", prepare_resume)

if __name__ == "__main__":
    sys.exit(main())
