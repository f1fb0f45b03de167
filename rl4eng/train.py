"""``python -m rl4eng.train env=battery algo=dqn``: train, then compare with baselines and optimum.

:func:`run` reads top to bottom as the pipeline: the config, the plant and the agent, the
baselines and the optimum, training, the final paired evaluation and the write. Everything that
touches the run folder (its lock, resume, checkpoints, the logger, signals, the failure record,
the final write) is the :class:`~rl4eng.run.Run`'s. It works as a plain import too::

    from rl4eng.train import run
    results = run(cfg)            # cfg: a composed rl4eng config (see conf/config.yaml)

Interrupting: SIGINT (Ctrl-C) or SIGTERM ends the current batch, writes ``checkpoint.pt`` and
exits (130 or 143) with the command that resumes, ``python -m rl4eng.train resume=RUN_DIR``: the
checkpoint's config (overrides on top), in its folder, to the results of a run never stopped.
"""

from __future__ import annotations

if __name__ == "__main__":  # the command: before the 3 s of imports, Ctrl-C exits in one line
    from rl4eng._startup import exit_quietly_on_interrupt

    exit_quietly_on_interrupt()

import sys
from contextlib import nullcontext
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from rl4eng.agents import build_agent
from rl4eng.cli import register_preparer, register_validator, run_hydra
from rl4eng.evaluate.harness import agent_result_name
from rl4eng.overrides import task_overrides
from rl4eng.plants import evaluation_envs
from rl4eng.run import Run, checked_env_config, hydra_job, shared
from rl4eng.run.checkpoint import checkpoint_in_use, load_checkpoint, resolve_checkpoint
from rl4eng.run.resume import (
    is_sweep_folder,
    prepare_resume,
    refuse_a_finished_run,
    restore_run,
    resumed_config,
)
from rl4eng.run.seeds import run_seeds

__all__ = ["main", "run", "validate"]


def run(cfg: DictConfig, out_dir: str | Path | None = None) -> dict[str, Any]:
    """Train the agent of ``cfg`` and write the paired comparison into ``out_dir``.

    With ``cfg.resume`` (a checkpoint or its run folder) the run continues from the checkpoint,
    with the checkpoint's config (and, under Hydra, the command line's overrides on top), in the
    checkpoint's folder unless ``out_dir`` says otherwise. ``cfg.seeds``: one run per seed
    (:func:`~rl4eng.run.seeds.run_seeds`: their results by seed). Returns ``results.json``;
    raises what :class:`~rl4eng.run.Run` raises (an interruption, a NaN, a config error).
    """
    if cfg.get("seeds"):  # several seeds, one after another in this process
        return run_seeds(run, cfg, out_dir)
    with Run(cfg, out_dir) as job:
        if job.finished is not None:  # a job of a resumed sweep that had finished
            return job.finished
        cfg = job.cfg  # a resumed run's: the checkpoint's, the overrides on top

        # The plant and the agent
        agent, train_env = build_agent(cfg, job.env_cfg, device=cfg.device)
        job.read_plant(train_env)
        eval_env, final_env = evaluation_envs(train_env, job.env_cfg, device=cfg.device)
        state = job.start(agent, eval_env.name)

        # Baselines and optimum: built and evaluated once per plant in a process
        starts = {"tune_seed": cfg.tune_seed, "seed": cfg.eval.seed}
        periodic = shared.evaluated_references(
            eval_env, episodes=cfg.periodic_eval_episodes, stream="validation", **starts
        )
        reference_returns = {
            n: float(r.returns.double().mean()) for n, r in periodic.results.items()
        }

        # Train
        state = job.train(agent, train_env, eval_env, reference_returns, state)

        # The final evaluation on the standard evaluation set (`ppo_oracle` where it saw more)
        name = agent_result_name(agent.name, job.train_params)
        evaluation, policies = shared.evaluate_with_references(
            {name: agent.eval_policy},
            final_env,
            episodes=cfg.eval.episodes,
            keep_trajectories=cfg.eval.plots,
            **starts,
        )

        # Write
        return job.finish(state, final_env, evaluation, policies, reference_returns, name)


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
        env_cfg = checked_env_config(cfg)
    else:
        payload = load_checkpoint(cfg.resume)
        with checkpoint_in_use(resolve_checkpoint(cfg.resume)):  # a hand-edited saved config
            cfg, _ = resumed_config(payload, cfg, task_overrides())
            env_cfg = checked_env_config(cfg)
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


def main() -> None:
    """Entry point of ``python -m rl4eng.train``."""
    run_hydra(hydra_job(run), config_name="config")


# The pre-flight checks the config before Hydra starts; run() checks it once more in the job
# (a sweep's jobs, a plain import), so the job itself is not checked twice.
register_validator("config", validate, in_job=False)
register_preparer("config", prepare_resume)

if __name__ == "__main__":
    sys.exit(main())
