"""A training run's lifecycle: one object owns it, its parts are one module each.

==================  ========================================================================
``run.py``          :class:`Run`: config check, folder, resume, signals, checkpoints, logger,
                    the failure record and the final write; :func:`hydra_job`
``loop.py``         the training loop and its hooks (evaluation, logging, progress, checkpoints)
``checkpoint.py``   ``checkpoint.pt``: written atomically, read with ``weights_only=True``
``resume.py``       what a resumed run or sweep continues with
``folder.py``       what a run leaves in its folder, and its lock
``logs.py``         the run's log file and its metrics loggers (CSV, TensorBoard, W&B)
``seeds.py``        ``seeds=[...]``: one run per seed in one process
``stacked.py``      the seeds trained together: one stacked agent, one loop, each seed's hooks
``shared.py``       the baselines, optimum and their evaluations, once per plant in a process
==================  ========================================================================
"""

from __future__ import annotations

__all__ = ["Run", "TrainState", "TrainingInterrupted", "checked_env_config", "hydra_job"]


def __getattr__(name: str):
    # Lazily: rl4eng.evaluate uses the folder and checkpoint modules, and the run uses evaluate.
    if name in ("Run", "checked_env_config", "hydra_job"):
        from rl4eng.run import run

        return getattr(run, name)
    if name in ("TrainState", "TrainingInterrupted"):
        from rl4eng.run import loop

        return getattr(loop, name)
    raise AttributeError(f"module 'rl4eng.run' has no attribute {name!r}")
