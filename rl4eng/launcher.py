"""``hydra/launcher=joblib`` for rl4eng: parallel jobs that survive one another, and Ctrl-C.

Hydra's joblib launcher runs the jobs on a loky pool. When one worker process dies (``kill -9``,
the kernel's OOM killer) loky breaks the whole pool: the other running jobs die too, queued jobs
never start, and the sweep ends in a ``TerminatedWorkerError`` traceback with no ``failed.json``
and no summary. Ctrl-C went to every worker at once and ended the sweep with no message.

:class:`SafeJoblibLauncher` takes the same settings (:func:`register` puts it in the place of the
plugin's, so ``hydra/launcher=joblib hydra.launcher.n_jobs=4`` works as before; only ``n_jobs``
matters) and runs the jobs on ``n_jobs`` worker processes of its own:

* each worker runs one job at a time, sent to it over a pipe; a worker that dies fails only the
  job it was running (a ``failed.json`` in that job's folder names the signal; its last
  checkpoint is kept), a new worker takes over, and every other job runs;
* the workers have their own process group, so a Ctrl-C (or a SIGTERM to the sweep) reaches the
  launcher only, which forwards it once to each running job: each checkpoints at the end of its
  batch and stops, queued jobs do not start, and the sweep prints the one command that continues
  it, ``python -m rl4eng.train -m resume=SWEEP_DIR`` (exit status 130 or 143); a second signal
  stops the jobs at once;
* multiprocessing's resource tracker (the helper process that removes leaked semaphores) may be
  killed by whoever cleans up processes: the launcher and the workers then start a new one
  without a word (Python warns, and a register racing the death prints tracebacks), and the
  sweep ends with one note that it happened. The jobs never depended on it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import multiprocessing
import os
import signal
import sys
import traceback
import types
import warnings
from collections import deque
from collections.abc import Callable
from multiprocessing.connection import wait
from pathlib import Path
from typing import Any, Optional

import cloudpickle
from hydra.core.hydra_config import HydraConfig
from hydra.core.singleton import Singleton
from hydra.core.utils import JobReturn, JobStatus, configure_log, filter_overrides, run_job
from hydra.core.utils import setup_globals as hydra_setup_globals
from hydra.plugins.launcher import Launcher
from omegaconf import open_dict

__all__ = ["SafeJoblibLauncher", "register"]

log = logging.getLogger(__name__)

#: set in a worker process: a job there leaves the sweep's resume command to the launcher.
WORKER_ENV = "RL4ENG_SWEEP_WORKER"


def _interrupt(signal_number: int, frame) -> None:
    raise KeyboardInterrupt


#: what multiprocessing warns when its resource tracker process was killed (it starts another).
TRACKER_DIED = "resource_tracker: process died unexpectedly"


def _from_resource_tracker(exc: BaseException | None) -> bool:
    """True when ``exc`` was raised inside multiprocessing's resource tracker client."""
    frames = traceback.extract_tb(exc.__traceback__) if exc is not None else []
    return isinstance(exc, OSError) and any(
        f.filename.endswith("resource_tracker.py") for f in frames
    )


def _quiet_resource_tracker() -> None:
    """A killed resource tracker costs this process no output (it restarts one by itself).

    A finalizer (a semaphore's unregister) that raced the tracker's death raises
    ``BrokenPipeError`` where nobody can catch it: such an "unraisable" error is dropped, any
    other still reaches the usual hook.
    """
    warnings.filterwarnings("ignore", message=TRACKER_DIED)
    previous = sys.unraisablehook

    def hook(unraisable) -> None:
        if not _from_resource_tracker(unraisable.exc_value):
            previous(unraisable)

    sys.unraisablehook = hook


def _worker(conn) -> None:
    """A worker process: run the jobs sent over ``conn`` until it closes."""
    os.setpgrp()  # a terminal's Ctrl-C reaches the launcher only, which forwards it once
    signal.signal(signal.SIGINT, _interrupt)
    signal.signal(signal.SIGTERM, _interrupt)
    os.environ[WORKER_ENV] = "1"
    _quiet_resource_tracker()
    from rl4eng.sweeps import SweepFailures

    try:
        conn.send(("ready", None))
    except (OSError, KeyboardInterrupt):  # the sweep ended while this worker started
        return
    while True:
        try:
            message = conn.recv_bytes()
        except (EOFError, OSError, KeyboardInterrupt):
            return
        idx, overrides, hydra_context, config, task_function, singleton_state = cloudpickle.loads(
            message
        )
        SweepFailures.refused.clear()
        try:
            # What hydra_joblib_launcher's execute_job does, and the job's folder sent first,
            # so that the launcher can record a failure there should this process die.
            hydra_setup_globals()
            Singleton.set_state(singleton_state)
            sweep_config = hydra_context.config_loader.load_sweep_config(config, list(overrides))
            with open_dict(sweep_config):
                sweep_config.hydra.job.id = f"{sweep_config.hydra.job.name}_{idx}"
                sweep_config.hydra.job.num = idx
            HydraConfig.instance().set_config(sweep_config)
            folder = Path(str(sweep_config.hydra.sweep.dir)) / str(sweep_config.hydra.sweep.subdir)
            conn.send(("started", str(folder.absolute())))
            ret = run_job(
                hydra_context=hydra_context,
                config=sweep_config,
                task_function=task_function,
                job_dir_key="hydra.sweep.dir",
                job_subdir_key="hydra.sweep.subdir",
            )
            result: tuple[str, Any] = ("done", ret)
        except SystemExit as exc:  # a job interrupted by a signal: 130/143
            result = ("exit", exc.code)
        except KeyboardInterrupt:
            result = ("exit", 128 + signal.SIGINT)
        except BaseException:
            result = ("error", traceback.format_exc())
        try:
            conn.send_bytes(cloudpickle.dumps((result, list(SweepFailures.refused))))
        except (OSError, KeyboardInterrupt):
            return


class _Slot:
    """One worker process and the job it runs."""

    def __init__(self, context) -> None:
        self.conn, child = context.Pipe()
        self.process = context.Process(target=_worker, args=(child,), name="rl4eng-worker")
        self.process.start()
        child.close()
        self.ready = False
        self.job: tuple[int, list[str]] | None = None
        self.folder: Path | None = None

    def close(self) -> None:
        self.conn.close()


def _signal_name(code: int | None) -> str:
    if code is not None and code < 0:
        try:
            return signal.Signals(-code).name
        except ValueError:
            pass
    return f"exit status {code}"


class SafeJoblibLauncher(Launcher):
    """Hydra's joblib launcher with rl4eng's own worker processes (see the module docstring)."""

    def __init__(self, **kwargs: Any) -> None:
        self.config = None
        self.task_function = None
        self.hydra_context = None
        self.joblib = kwargs

    def setup(self, *, hydra_context, task_function, config) -> None:
        self.config = config
        self.task_function = task_function
        self.hydra_context = hydra_context

    def launch(self, job_overrides, initial_job_idx: int) -> list[JobReturn]:
        hydra_setup_globals()
        assert self.config is not None and self.hydra_context is not None
        configure_log(self.config.hydra.hydra_logging, self.config.hydra.verbose)
        sweep_dir = Path(str(self.config.hydra.sweep.dir))
        sweep_dir.mkdir(parents=True, exist_ok=True)
        jobs = [(initial_job_idx + i, list(o)) for i, o in enumerate(job_overrides)]
        n_jobs = int(self.joblib.get("n_jobs") or 1)
        if n_jobs < 0:  # joblib's convention: -1 all cores, -2 all but one, ...
            n_jobs = max(1, (os.cpu_count() or 1) + 1 + n_jobs)
        n_jobs = max(1, min(n_jobs, len(jobs)))
        log.info(f"rl4eng joblib launcher: {len(jobs)} jobs on {n_jobs} worker processes")
        log.info(f"Launching jobs, sweep output dir : {sweep_dir}")
        for idx, overrides in jobs:
            log.info(f"\t#{idx} : {' '.join(filter_overrides(overrides))}")
        return _Pool(self, n_jobs, sweep_dir).run(jobs)


class _Pool:
    def __init__(self, launcher: SafeJoblibLauncher, size: int, sweep_dir: Path) -> None:
        self.launcher = launcher
        self.size = size
        self.sweep_dir = sweep_dir
        self.context = multiprocessing.get_context("spawn")
        self.slots: list[_Slot] = []
        self.stop: int | None = None  # the signal that stops the sweep
        self.signals = 0
        self.results: dict[int, JobReturn] = {}
        self.interrupted: list[int] = []
        self.tracker_restarted = False

    def _new_slot(self) -> _Slot:
        """A new worker; a resource tracker that died is replaced first, noted, not warned."""
        return self._tracker_checked(lambda: _Slot(self.context))

    def _tracker_checked(self, start: Callable[[], Any]) -> Any:
        """``start()`` after the resource tracker is checked (restarted if it died, noted)."""
        from multiprocessing import resource_tracker

        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            resource_tracker.ensure_running()
            result = start()
        for warning in caught:
            if TRACKER_DIED in str(warning.message):
                self.tracker_restarted = True
            else:
                warnings.showwarning(
                    warning.message, warning.category, warning.filename, warning.lineno
                )
        return result

    # ------------------------------------------------------------------------------- signals
    def _on_signal(self, signal_number: int, frame) -> None:
        self.signals += 1
        if self.stop is None:
            self.stop = signal_number
            busy = [s for s in self.slots if s.job is not None]
            print(
                f"rl4eng: {signal.Signals(signal_number).name}: {len(busy)} running job(s) "
                "checkpoint and stop; queued jobs do not start",
                file=sys.stderr,
                flush=True,
            )
        for slot in self.slots:
            if slot.job is not None and slot.process.is_alive():
                with contextlib.suppress(ProcessLookupError):
                    os.kill(slot.process.pid, signal_number)

    # ------------------------------------------------------------------------------- the loop
    def run(self, jobs: list[tuple[int, list[str]]]) -> list[JobReturn]:
        pending = deque(jobs)
        previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        for sig in previous:
            signal.signal(sig, self._on_signal)
        state = Singleton.get_state()
        try:
            while True:
                if self.stop is None:
                    while len(self.slots) < min(self.size, len(pending) + self._busy()):
                        self.slots.append(self._new_slot())
                    for slot in self.slots:
                        if slot.ready and slot.job is None and pending:
                            self._send(slot, pending.popleft(), state)
                if not self._busy() and (self.stop is not None or not pending):
                    break
                self._wait()
        finally:
            for slot in self.slots:
                slot.close()
            for slot in self.slots:
                slot.process.join(timeout=30)
                if slot.process.is_alive():
                    slot.process.kill()
                    slot.process.join()
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        self._tracker_checked(lambda: None)  # did it die while the workers ran?
        if self.tracker_restarted:
            print(
                "rl4eng: note: multiprocessing's resource tracker process died during the sweep "
                "and was started again; the jobs do not depend on it",
                file=sys.stderr,
                flush=True,
            )
        if self.stop is not None:
            name = signal.Signals(self.stop).name
            left = len(pending) + len(self.interrupted)
            print(
                f"rl4eng: sweep interrupted by {name}: {left} job(s) unfinished (those that were "
                "running saved a checkpoint); resume with: python -m rl4eng.train -m "
                f"resume={self.sweep_dir}",
                file=sys.stderr,
                flush=True,
            )
            sys.exit(128 + self.stop)
        return [self.results[idx] for idx, _ in jobs]

    def _busy(self) -> int:
        return sum(1 for s in self.slots if s.job is not None)

    def _send(self, slot: _Slot, job: tuple[int, list[str]], state) -> None:
        launcher = self.launcher
        idx, overrides = job
        slot.job, slot.folder = job, None
        slot.conn.send_bytes(
            cloudpickle.dumps(
                (
                    idx,
                    overrides,
                    launcher.hydra_context,
                    launcher.config,
                    launcher.task_function,
                    state,
                )
            )
        )

    def _wait(self) -> None:
        waitables: dict[Any, _Slot] = {}
        for slot in self.slots:
            waitables[slot.conn] = slot
            waitables[slot.process.sentinel] = slot
        for ready in wait(list(waitables)):
            slot = waitables[ready]
            if slot not in self.slots:
                continue
            if ready is slot.conn:
                try:
                    message = slot.conn.recv_bytes()
                except (EOFError, OSError):  # it died: its sentinel says so
                    continue
                self._receive(slot, cloudpickle.loads(message))
            elif not slot.process.is_alive() or slot.process.exitcode is not None:
                self._died(slot)

    def _receive(self, slot: _Slot, message) -> None:
        if message[0] == "ready":
            slot.ready = True
            return
        if message[0] == "started":
            slot.folder = Path(message[1])
            return
        (kind, value), refused = message
        from rl4eng.sweeps import SweepFailures

        SweepFailures.refused.extend(refused)
        idx, overrides = slot.job
        if kind == "done":
            ret = value
        else:
            if kind == "exit" and value in (128 + signal.SIGINT, 128 + signal.SIGTERM):
                self.interrupted.append(idx)
            elif kind == "error":
                print(
                    f"rl4eng: error: job #{idx} ({' '.join(overrides)}) failed: "
                    f"{value.strip().splitlines()[-1]}",
                    file=sys.stderr,
                )
                SweepFailures.refused.append(slot.folder.name if slot.folder else f"#{idx}")
            ret = self._no_result(overrides)
        self.results[idx] = ret
        slot.job, slot.folder = None, None

    def _died(self, slot: _Slot) -> None:
        """A worker process ended without a word: the job it ran failed, the others go on."""
        self.slots.remove(slot)
        slot.close()
        slot.process.join()
        if slot.job is None:
            return
        idx, overrides = slot.job
        how = _signal_name(slot.process.exitcode)
        if self.stop is not None and self.signals > 1:
            self.interrupted.append(idx)  # stopped at once by a second signal
        else:
            self._record_failure(idx, overrides, slot.folder, how)
        self.results[idx] = self._no_result(overrides)

    def _record_failure(self, idx: int, overrides: list[str], folder: Path | None, how: str):
        from rl4eng.io import write_json
        from rl4eng.sweeps import SweepFailures

        error = f"WorkerKilled: the job's worker process was killed by {how}"
        where = ""
        if folder is not None and folder.is_dir():
            values: dict[str, Any] = dict(o.split("=", 1) for o in overrides if "=" in o)
            if str(values.get("seed", "")).isdigit():
                values["seed"] = int(values["seed"])
            write_json(
                folder / "failed.json",
                {
                    "status": "failed",
                    "env": values.get("env"),
                    "algo": values.get("algo"),
                    "seed": values.get("seed"),
                    "job": {"num": idx, "overrides": overrides},
                    "error": error,
                    "error_type": "WorkerKilled",
                    "message": f"{error}; its last checkpoint (if any) is kept: `python -m "
                    f"rl4eng.train -m resume={self.sweep_dir}` continues it",
                    "traceback": None,
                },
            )
            where = f" (details in {folder / 'failed.json'})"
        else:
            SweepFailures.refused.append(f"#{idx}")
        print(
            f"rl4eng: error: job #{idx} ({' '.join(overrides)}) failed: {error}{where}; the "
            "other jobs go on",
            file=sys.stderr,
            flush=True,
        )

    @staticmethod
    def _no_result(overrides: list[str]) -> JobReturn:
        # What rl4eng.train's job returns for a failure under multirun: no score (an Optuna
        # trial that failed), never an exception that would end the sweep.
        return JobReturn(overrides=overrides, status=JobStatus.COMPLETED, _return_value=None)


#: the launcher's name in Hydra's config. Hydra instantiates only launchers of the
#: ``hydra_plugins`` namespace, found by scanning installed packages: :func:`register` makes
#: this class importable under that name and registers it through Hydra's ``Plugins.register``,
#: so that rl4eng ships no top-level package of its own.
PLUGIN_NAME = "hydra_plugins.rl4eng_launcher.SafeJoblibLauncher"


@dataclasses.dataclass
class JoblibConf:
    """``hydra/launcher=joblib``: the keys of hydra-joblib-launcher's config; only ``n_jobs`` is
    used (the others are accepted so that existing command lines keep working)."""

    _target_: str = PLUGIN_NAME
    #: jobs run at once; -1: one per CPU core, -2: all but one, ...
    n_jobs: int = -1
    backend: Optional[str] = None  # noqa: UP045 (OmegaConf needs typing.Optional)
    prefer: str = "processes"
    require: Optional[str] = None  # noqa: UP045
    verbose: int = 0
    timeout: Optional[float] = None  # noqa: UP045
    pre_dispatch: str = "2*n_jobs"
    batch_size: str = "auto"
    temp_folder: Optional[str] = None  # noqa: UP045
    max_nbytes: Optional[str] = None  # noqa: UP045
    mmap_mode: str = "r"


def register() -> None:
    """Make ``hydra/launcher=joblib`` this launcher (idempotent; before Hydra composes).

    The plugin's own ``hydra/launcher/joblib`` config is stored when Hydra scans the installed
    plugins (``Plugins.instance()``); the node stored after it here replaces it.
    """
    from hydra.core.config_store import ConfigStore
    from hydra.core.plugins import Plugins

    module_name, name = PLUGIN_NAME.rsplit(".", 1)
    module = sys.modules.get(module_name)
    if module is None:
        module = types.ModuleType(module_name, "rl4eng's joblib launcher: see rl4eng.launcher")
        setattr(module, name, type(name, (SafeJoblibLauncher,), {"__module__": module_name}))
        sys.modules[module_name] = module
    plugins = Plugins.instance()
    if PLUGIN_NAME not in plugins.class_name_to_class:
        plugins.register(getattr(module, name))
    ConfigStore.instance().store(
        group="hydra/launcher", name="joblib", node=JoblibConf, provider="rl4eng"
    )
