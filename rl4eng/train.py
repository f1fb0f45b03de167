"""``python -m rl4eng.train env=battery algo=dqn``: train, then compare with baselines and optimum.

:func:`run` reads top to bottom: build the envs and the agent, evaluate the baselines once,
train, run the final paired comparison, write ``results.json``, ``comparison.md`` and the plots
into the run folder. It works as a plain import too::

    from rl4eng.train import run
    results = run(cfg)            # cfg: a composed rl4eng config (see conf/config.yaml)

What the run stands on lives in its own modules: the typed configs and their checks
(:mod:`rl4eng.config`), the loop (:mod:`rl4eng.trainer`), resuming (:mod:`rl4eng.resume`), the
run folder's lock (:mod:`rl4eng.folders`), the metrics loggers (:mod:`rl4eng.logs`) and the
paired evaluation (:mod:`rl4eng.evaluate`).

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
import signal
import sys
import time
import traceback
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.checkpoint import StopOnSignal

from rl4eng.agents import AGENTS, build_agent
from rl4eng.checkpoint import (
    CHECKPOINT_NAME,
    checkpoint_in_use,
    load_checkpoint,
    resolve_checkpoint,
    save_checkpoint,
)
from rl4eng.cli import (
    ConfigError,
    disk_full_message,
    override_key,
    register_preparer,
    register_validator,
    run_dir,
    run_hydra,
    task_overrides,
)
from rl4eng.config import validate_config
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
from rl4eng.folders import FolderClaim, claim_folder
from rl4eng.io import atomic_write
from rl4eng.launcher import WORKER_ENV
from rl4eng.logs import make_logger
from rl4eng.plants import build_env, plant_of
from rl4eng.resume import (
    checkpoint_payload,
    drop_after_checkpoint,
    is_sweep_folder,
    prepare_resume,
    refuse_a_finished_run,
    restore_run,
    resumed_config,
    sweep_job,
)
from rl4eng.seeding import seed_everything
from rl4eng.trainer import NonFiniteError, TrainingInterrupted, TrainState, train

__all__ = ["env_config_for", "main", "run", "validate"]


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
            that another process is writing or that holds another run (see
            :func:`rl4eng.folders.claim_folder`).
    """
    folder = FolderClaim()
    with contextlib.ExitStack() as stack:
        try:
            return _run(cfg, out_dir, stack, folder)
        except Exception as exc:
            if folder.held_a_run and not folder.writing:
                # The folder holds a run (another process's, or the one being resumed) that this
                # attempt never started to change: no failure record may go into it.
                exc.keep_folder = True
            raise


def _run(cfg: DictConfig, out_dir, stack: contextlib.ExitStack, folder: FolderClaim) -> dict:
    wall_start = time.perf_counter()

    # Resume: the checkpoint's config, with the command line's overrides on top
    payload = None
    if cfg.get("resume") is not None and is_sweep_folder(cfg.resume):
        cfg, finished = sweep_job(cfg)
        if finished is not None:
            return finished
    if cfg.get("resume") is not None:
        payload = load_checkpoint(cfg.resume)
        folder.held_a_run = True  # a refusal from here on leaves no failure record in it
        cfg, applied = resumed_config(payload, cfg, task_overrides())
        print(
            f"resume: continuing {resolve_checkpoint(cfg.resume)} from frame "
            f"{int(payload['train']['frames']):,} of {int(cfg.algo.total_frames):,} with its "
            "saved config"
            + (f"; overrides on top: {' '.join(applied)}" if applied else " (no overrides)")
        )
    env_cfg = _checked_env_config(cfg)  # the job's one check of its config

    # Claim the run folder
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
        # Create the envs and the agent
        if env_cfg is not cfg.env:
            mode = env_cfg.action_mode
            # The tank names its discrete flow rates; a declared plant its levels per actuator.
            detail = ""
            if mode == "discrete" and "flow_rates" in env_cfg:
                detail = f" (flow rates {list(env_cfg.flow_rates)})"
            elif mode == "discrete" and "action_levels" in env_cfg:
                detail = f" ({env_cfg.action_levels} levels per actuator)"
            print(
                f"note: algo={cfg.algo.name} needs {mode} actions: training on "
                f"env.action_mode={mode}{detail}"
            )
        agent, train_env = build_agent(cfg, env_cfg, device=device)
        plant = plant_of(train_env)
        # What the plant read besides its config (a price file's content hash) is recorded
        # with the run's config and checkpoint: a resume on other data is refused.
        for key in plant.data_params:
            cfg.env[key] = env_cfg[key] = train_env.params.get(key)
        train_params = OmegaConf.to_container(env_cfg, resolve=True)
        eval_env, final_env = evaluation_envs(train_env, env_cfg, device=device)
        final_params = plant.eval_params(train_params, "final")
        resolved = OmegaConf.to_container(cfg, resolve=True)
        resolved["env"] = OmegaConf.to_container(env_cfg, resolve=True)
        state = None
        if payload is not None:
            state = restore_run(agent, payload, eval_env.name)
            refuse_a_finished_run(cfg.resume)  # a finished run is never rewritten

        # Everything is checked: only now does this run change anything in its folder. Whatever
        # an earlier attempt left goes: results only exist for a finished run, a failure record
        # only for a failed one, and a resumed run's logs end at its checkpoint.
        folder.writing = True
        for name in ("results.json", "failed.json"):
            (out_dir / name).unlink(missing_ok=True)
        if payload is not None:
            drop_after_checkpoint(out_dir, int(payload["train"]["frames"]))
        atomic_write(out_dir / "config.yaml", OmegaConf.to_yaml(resolved))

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
                checkpoint_path, checkpoint_payload(agent, state, cfg, env_cfg, eval_env.name)
            )
            saved_frames.append(state.frames)
            # What was logged up to the checkpoint is on disk with it (CSV writes at once;
            # TensorBoard's writer queues events).
            _flush(logger, cfg)

        # Train (with the settings the agent derived from the plant where the config left them)
        algo = agent.cfg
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

        # Evaluate: the final comparison on the standard evaluation set
        if final_params != plant.eval_params(train_params, "periodic"):
            references = reference_policies(final_env, tune_seed=cfg.tune_seed)
        # Named as evaluate names it: `ppo_oracle` where it observed the hidden parameters.
        name = agent_result_name(agent.name, train_params)
        policies = {**references, name: agent.eval_policy}
        evaluation = evaluate(
            policies, final_env, cfg.eval.episodes, cfg.eval.seed, keep_trajectories=cfg.eval.plots
        )

        # Write: the learning curve, results.json, comparison.md and the figures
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
        # The final events are on disk when the run returns (they were written only when
        # TensorBoard's writer happened to be garbage-collected).
        _flush(logger, cfg)
    print(comparison_table(plant, results["policies"]))
    if results["optimal_note"]:
        print(results["optimal_note"].replace("**", ""))
    total = time.perf_counter() - wall_start
    print(f"run folder: {out_dir}")
    print(f"trained {state.frames:,} frames in {state.wall_s:.1f} s; whole run {total:.1f} s")
    return results


# ------------------------------------------------------------------------- the run's helpers
def env_config_for(cfg: DictConfig) -> DictConfig:
    """The env config the algorithm will train on (discrete flow rates for DQN/Q-learning).

    An algorithm that needs discrete actions on a plant with an ``action_mode`` gets the discrete
    mode automatically; the switch is printed and saved with the run's config. If the user asked
    for continuous actions explicitly, that cannot work, and is an error.
    """
    agent_cls, _ = AGENTS[cfg.algo.name]
    env_cfg = cfg.env
    mode = env_cfg.get("action_mode")
    if mode not in ("continuous", "discrete") or agent_cls.supports(discrete=mode == "discrete"):
        return env_cfg
    other = "discrete" if mode == "continuous" else "continuous"
    if any(override_key(o) == "env.action_mode" for o in task_overrides()):
        fit = sorted(a for a, (c, _) in AGENTS.items() if c.supports(discrete=mode == "discrete"))
        raise ConfigError(
            f"algo={cfg.algo.name} needs {other} actions but env.action_mode={mode} was "
            f"asked for: use env.action_mode={other} or algo={' or algo='.join(fit)}"
        )
    env_cfg = env_cfg.copy()
    env_cfg.action_mode = other
    return env_cfg


def evaluation_envs(train_env, env_cfg: DictConfig, *, device: str = "cpu") -> tuple[Any, Any]:
    """The plants of the periodic and of the final evaluation (one plant each).

    The plant may judge on other draws than it trains on (a held-out split of its data).
    """
    plant = plant_of(train_env)
    train_params = OmegaConf.to_container(env_cfg, resolve=True)
    periodic = build_env(plant.eval_params(train_params, "periodic"), batch_size=1, device=device)
    final = build_env(plant.eval_params(train_params, "final"), batch_size=1, device=device)
    return periodic, final


def _checked_env_config(cfg: DictConfig) -> DictConfig:
    """The env config of ``cfg`` (:func:`env_config_for`), once ``cfg``'s values are checked.

    The values are checked by the config dataclasses (:func:`rl4eng.config.validate_config`);
    ``eval.start``, if given, must be a state of the plant. A bad env parameter itself is the
    failure of the job that builds the plant.
    """
    validate_config(cfg)
    env_cfg = env_config_for(cfg)
    start = figure_options(cfg)["start"]
    if start:
        check_start(build_env(env_cfg, batch_size=1), start)
    return env_cfg


def _flush(logger, cfg: DictConfig) -> None:
    # TensorBoard's writer queues events; the other loggers write at once.
    flush = getattr(getattr(logger, "experiment", None), "flush", None)
    if cfg.logger.backend == "tensorboard" and callable(flush):
        flush()


def _interrupted(
    signal_name: str, saved_frames: list[int], total_frames: int, checkpoint: Path
) -> TrainingInterrupted:
    """A :class:`TrainingInterrupted` that says where the run stands and how to resume."""
    frames = saved_frames[-1] if saved_frames else 0
    return TrainingInterrupted(
        signal_name, frames, int(total_frames), checkpoint if saved_frames else None
    )


# ------------------------------------------------------------------------------- the command
def validate(cfg: DictConfig) -> None:
    """The pre-flight of ``python -m rl4eng.train``: everything checked before Hydra starts.

    Raises :class:`ConfigError` for values that cannot work, and, with ``resume`` set, for a
    checkpoint that does not fit: the config checked is then the one the run will continue with
    (the checkpoint's, with the command line's overrides on top: :func:`resumed_config`).
    """
    payload = None
    if cfg.get("resume") is not None and is_sweep_folder(cfg.resume):
        cfg = cfg.copy()
        cfg.resume = None  # -m resume=SWEEP_DIR: each job resumes from its own folder
    if cfg.get("resume") is None:
        env_cfg = _checked_env_config(cfg)
    else:
        payload = load_checkpoint(cfg.resume)
        with checkpoint_in_use(resolve_checkpoint(cfg.resume)):  # a hand-edited saved config
            cfg, _ = resumed_config(payload, cfg, task_overrides())
            env_cfg = _checked_env_config(cfg)
    single = not any(a in ("-m", "--multirun") for a in sys.argv[1:])
    if single or payload is not None:
        # A single run builds here what it will build first (the agent, its training plants and
        # the plants it is judged on: a data file's held-out years), so that a bad env parameter
        # or a setting the agent refuses fails before Hydra makes the run folder. In a sweep it
        # is the failure of the jobs with that value (each records it), and the other jobs go on.
        # A checkpoint that does not fit the config (resume=RUN 'algo.hidden=[64,64]'), or was
        # edited by hand, is refused here: before Hydra or the run change anything in its folder.
        with (
            checkpoint_in_use(resolve_checkpoint(cfg.resume))
            if payload is not None
            else nullcontext()
        ):
            agent, train_env = build_agent(cfg, env_cfg, device=cfg.device)
            if payload is not None:
                restore_run(agent, payload, train_env.name, quiet=True)
            if single:
                evaluation_envs(train_env, env_cfg, device=cfg.device)
    if payload is not None:
        # Last: a checkpoint that is broken or does not fit says so first.
        refuse_a_finished_run(cfg.resume)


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


# The pre-flight checks the config before Hydra starts; run() checks it once more in the job
# (a sweep's jobs, a plain import), so the job itself is not checked twice.
register_validator("config", validate, in_job=False)
register_preparer("config", prepare_resume)

if __name__ == "__main__":
    sys.exit(main())
