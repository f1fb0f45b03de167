"""One training run, from its config to its ``results.json``: :class:`Run` owns its lifecycle.

A :class:`Run` is the only thing that touches a run's folder. Entered, it checks the config
(:func:`checked_env_config`), continues a checkpoint's config where ``resume=`` asks
(:mod:`rl4eng.run.resume`), claims and locks the folder (:mod:`rl4eng.run.folder`), seeds the
process and takes SIGINT/SIGTERM. :meth:`Run.start` restores the checkpoint into the agent and,
once everything is checked, clears what an earlier attempt left and writes ``config.yaml``;
:meth:`Run.train` runs the loop (:mod:`rl4eng.run.loop`) with its hooks (periodic evaluation,
the metrics logger of :mod:`rl4eng.run.logs`, progress, checkpoints of
:mod:`rl4eng.run.checkpoint`); :meth:`Run.finish` writes the learning curve, ``results.json``,
``comparison.md`` and the figures. :func:`hydra_job` turns a run's failure into its record
(``failed.json``) and a stop into the command that resumes it.

In the manner of BenchMARL's ``Experiment``; TorchRL's ``Trainer`` and ``instantiate_trainer``
are not used because the trainer owns one loss and optimiser where our agents own their updates
(the loop says more), but its ``StopOnSignal`` and ``GlobalRNGState`` are.
"""

from __future__ import annotations

import contextlib
import functools
import os
import sys
import time
import traceback
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.checkpoint import StopOnSignal

from rl4eng.agents import env_config_for
from rl4eng.cli import ConfigError, disk_full_message, run_dir
from rl4eng.config import validate_config
from rl4eng.errors import NonFiniteError
from rl4eng.evaluate.write import check_start, comparison_table, figure_options, write_outputs
from rl4eng.io import atomic_write, write_json
from rl4eng.launcher import WORKER_ENV
from rl4eng.overrides import task_overrides
from rl4eng.plants import build_env, plant_of
from rl4eng.run.checkpoint import (
    CHECKPOINT_NAME,
    load_checkpoint,
    resolve_checkpoint,
    save_checkpoint,
)
from rl4eng.run.folder import FolderClaim, claim_folder
from rl4eng.run.logs import make_logger
from rl4eng.run.loop import (
    Checkpointing,
    Hook,
    KeepBest,
    Loop,
    MetricsLog,
    PeriodicEvaluation,
    ProgressBar,
    TrainingInterrupted,
    TrainState,
)
from rl4eng.run.resume import (
    checkpoint_payload,
    drop_after_checkpoint,
    is_sweep_folder,
    refuse_a_finished_run,
    restore_run,
    resumed_config,
    sweep_job,
)
from rl4eng.seeding import seed_everything

__all__ = ["Run", "checked_env_config", "hydra_job"]


class Run:
    """A training run's folder, lock, config, resume, signals, checkpoints, logger and results.

    Used as a context manager around the pipeline (:func:`rl4eng.train.run`)::

        with Run(cfg) as job:
            agent, train_env = build_agent(job.cfg, job.env_cfg)
            ...
            state = job.start(agent, eval_env.name)
            state = job.train(agent, train_env, eval_env, reference_returns, state)
            results = job.finish(state, final_env, evaluation, policies, reference_returns)

    Attributes:
        cfg: the run's config (a resumed run's: the checkpoint's, the overrides on top).
        env_cfg: the env config the agent trains on (:func:`checked_env_config`).
        finished: a finished job's results, for ``-m resume=SWEEP``: nothing is to be done.
        out_dir: the run folder.

    Raises (on entering, or from the methods):
        TrainingInterrupted: SIGINT/SIGTERM arrived; its ``checkpoint`` (``None`` if training
            had not started) and ``frames`` say where the run can resume from.
        NonFiniteError: training produced a NaN or infinity (the last good checkpoint is kept).
        ConfigError: a value that cannot work, a checkpoint that does not fit, or a run folder
            that another process is writing or that holds another run. An error raised before
            the run changed its folder is marked ``keep_folder``: no failure record goes there.
    """

    def __init__(
        self,
        cfg: DictConfig,
        out_dir: str | Path | None = None,
        *,
        stop: StopOnSignal | None = None,
    ) -> None:
        """``stop``: the signal handler of several runs trained together (one process has one
        handler per signal); by default the run installs its own."""
        self.cfg = cfg
        self.out_dir = None if out_dir is None else Path(out_dir)
        self.env_cfg: DictConfig | None = None
        self.finished: dict[str, Any] | None = None
        self.payload: dict[str, Any] | None = None
        self.folder = FolderClaim()
        self.saved_frames: list[int] = []
        self.logger = None
        self.agent = None
        self.env_name: str | None = None  #: the plant's name, as the checkpoint records it
        self.in_loop = False
        self.wall_start = time.perf_counter()
        self._stack = contextlib.ExitStack()
        self._signals = contextlib.ExitStack()
        self.stop: StopOnSignal | None = stop
        #: the seeds this run trained beside, as one stack (``train.trained_with`` of its
        #: results: its ``wall_s`` is the stack's); ``None`` for a run trained alone.
        self.trained_with: list[int] | None = None

    # ---------------------------------------------------------------------------- lifecycle
    def __enter__(self) -> Run:
        self._stack.__enter__()
        try:
            self._open()
        except BaseException:
            self.__exit__(*sys.exc_info())
            raise
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if isinstance(exc, Exception) and self.folder.held_a_run and not self.folder.writing:
            # The folder holds a run (another process's, or the one being resumed) that this
            # attempt never started to change: no failure record may go into it.
            exc.keep_folder = True
        return bool(self._stack.__exit__(exc_type, exc, tb))

    def _open(self) -> None:
        """Resume's config, the config check, the folder, threads, seeds and signals."""
        cfg = self.cfg
        if cfg.get("resume") is not None and is_sweep_folder(cfg.resume):
            cfg, self.finished = sweep_job(cfg)
            if self.finished is not None:
                self.cfg = cfg
                return
        if cfg.get("resume") is not None:
            self.payload = load_checkpoint(cfg.resume)
            self.folder.held_a_run = True  # a refusal from here on leaves no failure record
            cfg, applied = resumed_config(self.payload, cfg, task_overrides())
            self.saved_frames.append(self.resumed_at)
            print(
                f"resume: continuing {resolve_checkpoint(cfg.resume)} from frame "
                f"{self.resumed_at:,} of {int(cfg.algo.total_frames):,} with its saved config"
                + (f"; overrides on top: {' '.join(applied)}" if applied else " (no overrides)")
            )
        self.cfg = cfg
        self.env_cfg = checked_env_config(cfg)  # the job's one check of its config
        self._claim_folder()
        torch.set_num_threads(cfg.threads)
        seed_everything(cfg.seed)
        # SIGINT/SIGTERM: inside the training loop, a stop request handled at the end of the
        # batch (checkpoint, then TrainingInterrupted); anywhere else, one at once.
        if self.stop is None:
            self._stack.enter_context(self._signals)
            self.stop = self._signals.enter_context(StopOnSignal(on_request=self._interrupt_now))
        _note_action_mode(cfg, self.env_cfg)

    def _claim_folder(self) -> None:
        if self.out_dir is None:
            try:
                self.out_dir = run_dir()
            except ValueError:  # a plain import: a resumed run stays in its folder
                if self.payload is None:
                    raise
                self.out_dir = resolve_checkpoint(self.cfg.resume).parent
        self.out_dir = Path(self.out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        claim_folder(self.out_dir, self._stack, self.folder, resuming=self.payload is not None)

    @property
    def resumed_at(self) -> int | None:
        """The frame of the checkpoint a resumed run continues from (``None``: a fresh run)."""
        return None if self.payload is None else int(self.payload["train"]["frames"])

    @property
    def checkpoint_path(self) -> Path:
        return self.out_dir / CHECKPOINT_NAME

    @property
    def train_params(self) -> dict[str, Any]:
        """The env config the agent trains on, as plain data."""
        return OmegaConf.to_container(self.env_cfg, resolve=True)

    def read_plant(self, train_env) -> None:
        """What the plant read besides its config (a price file's content hash) joins the run's
        config and checkpoint: a resume on other data is refused."""
        for key in plant_of(train_env).data_params:
            self.cfg.env[key] = self.env_cfg[key] = train_env.params.get(key)

    def start(self, agent, env_name: str) -> TrainState | None:
        """The checkpoint into ``agent`` (a resume); then the folder is this run's to write.

        Whatever an earlier attempt left goes: results only exist for a finished run, a failure
        record only for a failed one, and a resumed run's logs end at its checkpoint. Returns
        the progress to continue from (``None``: a fresh run).
        """
        self.agent, self.env_name = agent, env_name
        state = None
        if self.payload is not None:
            state = restore_run(agent, self.payload, env_name)
            refuse_a_finished_run(self.cfg.resume)  # a finished run is never rewritten
        # Everything is checked: only now does this run change anything in its folder.
        self.folder.writing = True
        for name in ("results.json", "failed.json"):
            (self.out_dir / name).unlink(missing_ok=True)
        if self.payload is not None:
            drop_after_checkpoint(self.out_dir, self.resumed_at)
        resolved = OmegaConf.to_container(self.cfg, resolve=True)
        resolved["env"] = self.train_params
        atomic_write(self.out_dir / "config.yaml", OmegaConf.to_yaml(resolved))
        return state

    # ------------------------------------------------------------------------------ training
    def train(
        self,
        agent,
        train_env,
        eval_env,
        reference_returns: Mapping[str, float],
        state: TrainState | None,
    ) -> TrainState:
        """The training loop with its hooks: evaluation, logging, progress, checkpoints."""
        loop = Loop(
            agent,
            train_env,
            total_frames=agent.cfg.total_frames,
            hooks=self.hooks(agent, eval_env, reference_returns),
            state=state,
            stop=self.stop,
        )
        with self.training(agent.cfg.total_frames):
            state = loop.run()
        return state

    def hooks(self, agent, eval_env, reference_returns: Mapping[str, float]) -> list[Hook]:
        """The loop's hooks for this run (its logger opened): evaluation, logging, progress,
        checkpoints into this run's folder."""
        cfg, algo = self.cfg, agent.cfg  # the settings the agent derived from the plant
        self.logger = make_logger(
            cfg.logger,
            self.out_dir,
            f"{eval_env.name}_{agent.name}_seed{cfg.seed}",
            resumed_at=self.resumed_at,
        )
        return [
            PeriodicEvaluation(
                eval_env,
                interval=algo.eval_interval,
                episodes=cfg.periodic_eval_episodes,
                seed=cfg.eval.seed,
                reference_returns=reference_returns,
            ),
            *([KeepBest()] if algo.keep_best else []),
            MetricsLog(self.logger),
            ProgressBar(enabled=cfg.progress),
            Checkpointing(cfg.checkpoint_interval or algo.eval_interval, self._save),
        ]

    @contextlib.contextmanager
    def training(self, total_frames: int):
        """Around a training loop: a signal is the loop's to handle at the end of its batch, and
        an interruption or a NaN says where this run stands (its checkpoint, how to resume)."""
        self.in_loop = True
        try:
            yield
        except TrainingInterrupted as exc:
            raise self._interrupted(exc.signal_name, exc.total_frames) from None
        except NonFiniteError as exc:
            kept = (
                f"the last good checkpoint (frame {self.saved_frames[-1]:,}) is kept in "
                f"{self.checkpoint_path}"
                if self.saved_frames
                else "no checkpoint had been written yet"
            )
            raise NonFiniteError(f"{exc}: training stopped; {kept}") from None
        finally:
            self.in_loop = False
        if self.stop.requested:  # arrived during the last batch or the final checkpoint
            raise self._interrupted(self.stop.signal_name, total_frames)

    def _save(self, state: TrainState) -> None:
        payload = checkpoint_payload(self.agent, state, self.cfg, self.env_cfg, self.env_name)
        save_checkpoint(self.checkpoint_path, payload)
        self.saved_frames.append(state.frames)
        # What was logged up to the checkpoint is on disk with it.
        self._flush()

    def _interrupt_now(self, name: str) -> None:
        if not self.in_loop:
            raise self._interrupted(name, self.cfg.algo.total_frames)

    def _interrupted(self, signal_name: str, total_frames: int) -> TrainingInterrupted:
        """A :class:`TrainingInterrupted` that says where the run stands and how to resume."""
        saved = self.saved_frames
        checkpoint = self.checkpoint_path if saved and self.out_dir is not None else None
        return TrainingInterrupted(
            signal_name, saved[-1] if saved else 0, int(total_frames), checkpoint
        )

    def _flush(self) -> None:
        # TensorBoard's writer queues events; the other loggers write at once.
        flush = getattr(getattr(self.logger, "experiment", None), "flush", None)
        if self.cfg.logger.backend == "tensorboard" and callable(flush):
            flush()

    # ---------------------------------------------------------------------------- the write
    def finish(
        self,
        state: TrainState,
        final_env,
        evaluation,
        policies: Mapping[str, Any],
        reference_returns: Mapping[str, float],
        name: str,
    ) -> dict[str, Any]:
        """The learning curve, ``results.json``, ``comparison.md`` and the figures; the results.

        ``name``: the agent's name in the table (``ppo_oracle`` where it observed the hidden
        parameters).
        """
        cfg, plant = self.cfg, plant_of(final_env)
        kept = _kept_point(state.history)
        if cfg.eval.plots:
            self._plot_learning_curve(state, reference_returns, plant.reference)
        header = {
            "env": self.env_name,
            "algo": name,
            "seed": int(cfg.seed),
            "env_params": self.train_params,
            "eval_env_params": plant.eval_params(self.train_params, "final"),
            "train": {
                "frames": state.frames,
                "wall_s": state.wall_s,
                "fps": state.frames / max(state.wall_s, 1e-9),
                "episodes": len(state.episode_returns),
                **({} if self.trained_with is None else {"trained_with": self.trained_with}),
                **({} if kept is None else {"policy_from_frame": int(kept["frames"])}),
            },
            "history": state.history,
            "periodic_eval": {
                "episodes": cfg.periodic_eval_episodes,
                "references": dict(reference_returns),
            },
        }
        if self.payload is not None:
            header["resumed_from_frame"] = self.resumed_at
        results = write_outputs(
            self.out_dir, final_env, evaluation, header, policies=policies, **figure_options(cfg)
        )
        self._signals.close()  # the run is written: a signal from here ends the process as usual
        if self.logger is not None:
            final = results["policies"][name]
            self.logger.log_scalar("final/return", final["return_mean"], step=state.frames)
            if final["score"] is not None:
                self.logger.log_scalar("final/score", final["score"], step=state.frames)
            self._flush()  # the final events are on disk when the run returns
        print(comparison_table(plant, results["policies"]))
        if results["optimal_note"]:
            print(results["optimal_note"].replace("**", ""))
        if kept is not None and kept is not state.history[-1]:
            print(
                f"{name}: the policy judged is the one of frame {kept['frames']:,}, the best "
                f"on the validation starts ({_eval_text(kept)}; the last: "
                f"{_eval_text(state.history[-1])}; algo.keep_best)"
            )
        total = time.perf_counter() - self.wall_start
        print(f"run folder: {self.out_dir}")
        print(f"trained {state.frames:,} frames in {state.wall_s:.1f} s; whole run {total:.1f} s")
        return results

    def _plot_learning_curve(
        self, state: TrainState, references: Mapping[str, float], reference: str | None
    ) -> None:
        from rl4eng.plots import plot_learning_curve

        agent, cfg = self.agent, self.cfg
        plot_learning_curve(
            state.history,
            self.out_dir / "learning_curve.png",
            references=references,
            reference=reference,
            name=agent.name,
            title=f"{agent.name} on {self.env_name} (seed {cfg.seed}): periodic evaluation "
            f"on {cfg.periodic_eval_episodes} starts",
        )


def _kept_point(history):
    """The periodic evaluation whose policy ``algo.keep_best`` kept (``None``: none was)."""
    return next((h for h in history if h.get("kept")), None)


def _eval_text(point) -> str:
    score = point.get("eval_score")
    return f"score {score:.3f}" if score is not None else f"return {point['eval_return']:.4g}"


# ------------------------------------------------------------------------- the config check
def checked_env_config(cfg: DictConfig) -> DictConfig:
    """The env config of ``cfg`` (:func:`rl4eng.agents.env_config_for`), once it is checked.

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


def _note_action_mode(cfg: DictConfig, env_cfg: DictConfig) -> None:
    """Say so when the algorithm trains on the other action mode than the plant's config."""
    if env_cfg is cfg.env:
        return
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


# ---------------------------------------------------------------------------- the Hydra job
def hydra_job(run: Callable[[DictConfig], dict[str, Any]]) -> Callable[[DictConfig], Any]:
    """One Hydra job of ``run``, returning its validation score (what a sweeper maximises).

    A job that raises leaves ``failed.json`` (the error, its traceback, the job's overrides) in
    its run folder, and never a ``results.json``. Under multirun (``-m``) it then returns
    ``None``, so the launcher goes on with the other jobs and an Optuna sweep records a failed
    trial; a single run ends with a one-line error and a non-zero exit status (2 for a config
    error). A run stopped by SIGINT/SIGTERM is not a failure: it says how to resume and exits
    with 130/143.
    """

    @functools.wraps(run)  # Hydra names the job (and its log file) after run's module: train
    def job(cfg: DictConfig) -> float | None:
        from hydra.core.hydra_config import HydraConfig

        try:
            results = run(cfg)
        except TrainingInterrupted as exc:
            if not HydraConfig.initialized():
                raise
            _exit_interrupted(exc, _sweep_dir())
        except KeyboardInterrupt:  # a second signal while the first was being handled
            print("rl4eng: interrupted twice: stopped at once", file=sys.stderr)
            sys.exit(130)
        except Exception as exc:
            if not HydraConfig.initialized():  # a plain call, outside Hydra: nowhere to record
                raise
            return _record_failure(exc, cfg)
        # The objective a Hydra sweeper (Optuna) maximises: the agent's score at the periodic
        # evaluation of the policy judged (the last, or the one algo.keep_best kept), on
        # validation starts (the mean over a seeds run's seeds). Never the final table's
        # evaluation starts: what a search selects on must not be what the result is judged on.
        runs = list(results["seeds"].values()) if "seeds" in results else [results]
        history = [r.get("history") or [{}] for r in runs]
        scores = [(_kept_point(h) or h[-1]).get("eval_score") for h in history]
        return None if None in scores else sum(scores) / len(scores)

    return job


def _sweep_dir() -> Path | None:
    """The sweep's folder in a multirun job, ``None`` in a single run."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    hydra_cfg = HydraConfig.get()
    if hydra_cfg.mode != RunMode.MULTIRUN:
        return None
    return Path(hydra_cfg.sweep.dir).absolute()


def _record_failure(exc: Exception, cfg: DictConfig) -> None:
    """``failed.json`` in the job's folder (unless it holds a run this attempt never changed)."""
    from hydra.core.hydra_config import HydraConfig

    hydra_cfg = HydraConfig.get()
    out_dir = Path(hydra_cfg.runtime.output_dir)
    multirun = _sweep_dir() is not None
    lines = str(exc).strip().splitlines()
    error = f"{type(exc).__name__}: {lines[0]}" if lines else type(exc).__name__
    overrides = list(hydra_cfg.overrides.task)
    job_name = f"job #{OmegaConf.select(hydra_cfg, 'job.num')} ({' '.join(overrides)})"
    full = disk_full_message(exc, out_dir)
    if full is not None:
        error = full
    if getattr(exc, "keep_folder", False) or full is not None:
        # A run (another process's, or the one being resumed) that this attempt never
        # changed: neither its results nor a failure record of this attempt go there.
        if multirun:
            print(
                f"rl4eng: error: {job_name} failed: {error}; the other jobs go on", file=sys.stderr
            )
            from rl4eng.sweeps import SweepFailures

            SweepFailures.refused.append(out_dir.name)
            return None
        if isinstance(exc, ConfigError):
            raise exc
        kept = "" if full is not None else f" ({out_dir} left as it was)"
        print(f"rl4eng: error: {error}{kept}", file=sys.stderr)
        sys.exit(1)
    out_dir.mkdir(parents=True, exist_ok=True)
    # A results.json written before the failure would pass the run off as finished.
    (out_dir / "results.json").unlink(missing_ok=True)
    record = {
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
    }
    write_json(out_dir / "failed.json", record)
    where = out_dir / "failed.json"
    if multirun:
        print(
            f"rl4eng: error: {job_name} failed: {error} (details in {where}); the other jobs go on",
            file=sys.stderr,
        )
        return None
    if isinstance(exc, ConfigError) or os.environ.get("HYDRA_FULL_ERROR") == "1":
        raise exc  # run_hydra turns a ConfigError into its one-line error (exit status 2)
    print(f"rl4eng: error: {error} (traceback in {where})", file=sys.stderr)
    sys.exit(1)


def _exit_interrupted(exc: TrainingInterrupted, sweep: Path | None = None) -> None:
    """Where the run stands, how to resume it, and exit status 128 + the signal number.

    A job of a sweep (``sweep``: its folder) says where it stopped; the command that resumes is
    the sweep's, printed once by rl4eng's launcher (or here, for jobs run one after another).
    """
    import signal

    if sweep is not None:
        where = "before training started" if exc.checkpoint is None else f"at frame {exc.frames:,}"
        saved = "" if exc.checkpoint is None else f": checkpoint saved in {exc.checkpoint}"
        print(f"rl4eng: a job interrupted by {exc.signal_name} {where}{saved}", file=sys.stderr)
        if not os.environ.get(WORKER_ENV):
            print(
                f"rl4eng: resume the sweep with: python -m rl4eng.train -m resume={sweep}",
                file=sys.stderr,
            )
    elif getattr(exc, "resume", None) is not None:  # a seeds run: resumed as a whole
        where = "" if exc.checkpoint is None else f" at frame {exc.frames:,} of a seed"
        print(
            f"rl4eng: interrupted by {exc.signal_name}{where}\nrl4eng: resume with: python -m "
            f"rl4eng.train resume={exc.resume}",
            file=sys.stderr,
        )
    elif exc.checkpoint is None:
        print(
            f"rl4eng: interrupted by {exc.signal_name} before training started: nothing to resume",
            file=sys.stderr,
        )
    else:
        where = (
            f"at frame {exc.frames:,} of {exc.total_frames:,}"
            if exc.frames < exc.total_frames
            else f"after training ({exc.frames:,} frames), before the final evaluation"
        )
        print(
            f"rl4eng: interrupted by {exc.signal_name} {where}: checkpoint saved in "
            f"{exc.checkpoint}\nrl4eng: resume with: python -m rl4eng.train "
            f"resume={exc.checkpoint.parent}",
            file=sys.stderr,
        )
    try:
        number = int(signal.Signals[exc.signal_name])
    except KeyError:
        number = int(signal.SIGINT)
    sys.exit(128 + number)
