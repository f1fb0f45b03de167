"""``python -m rl4eng.train env=battery algo=dqn``: train, then compare with baselines and optimum.

Reads top to bottom: build the envs, build the agent, evaluate the baselines once, train, run the
final paired comparison, write ``results.json``, ``comparison.md`` and the plots into the run
folder. Works as a plain import too::

    from rl4eng.train import run
    results = run(cfg)            # cfg: a composed rl4eng config (see conf/config.yaml)
"""

from __future__ import annotations

import os
import random
import sys
import time
import traceback
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from rl4eng.agents import AGENTS, Agent, IncompatibleEnv, make_agent
from rl4eng.checkpoint import CHECKPOINT_NAME, save_checkpoint
from rl4eng.cli import ConfigError, build_env, register_validator, run_dir, run_hydra
from rl4eng.config import LOGGER_BACKENDS
from rl4eng.envs import EngineeringEnv
from rl4eng.evaluate import (
    comparison_table,
    evaluate,
    reference_policies,
    write_json,
    write_outputs,
)
from rl4eng.seeding import derive_seed
from rl4eng.trainer import TrainState, train

__all__ = ["main", "rebuild_agent", "run", "validate"]


def validate(cfg: DictConfig) -> None:
    """Raise :class:`ConfigError` for values that cannot work (before any work starts)."""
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
    ]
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
    _ = env_config_for(cfg)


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
    try:
        from hydra.core.hydra_config import HydraConfig

        overrides = HydraConfig.get().overrides.task
    except ValueError:  # not running under Hydra (plain import)
        return False
    return any(o.split("=", 1)[0].lstrip("+~") == key for o in overrides)


def seed_everything(seed: int) -> None:
    """Seed the global generators the TorchRL modules draw from (exploration, buffer sampling)."""
    stream = derive_seed(seed, "global")
    torch.manual_seed(stream)
    np.random.seed(stream % (2**32))  # noqa: NPY002 (third-party code may draw from it)
    random.seed(stream)


def make_logger(cfg: DictConfig, out_dir: Path, run_name: str):
    """A TorchRL logger writing into the run folder (``None`` for ``logger.backend=none``)."""
    backend = cfg.backend
    if backend == "none":
        return None
    from torchrl.record.loggers import CSVLogger

    if backend == "csv":
        return CSVLogger(exp_name="logs", log_dir=str(out_dir))
    extra = {"tensorboard": "tensorboard", "wandb": "wandb"}[backend]
    try:
        __import__("tensorboard" if backend == "tensorboard" else "wandb")
    except ImportError:
        raise ConfigError(
            f"logger={backend} needs the {extra} package: pip install -e '.[{extra}]'"
        ) from None
    if backend == "tensorboard":
        from torchrl.record.loggers import TensorboardLogger

        return TensorboardLogger(exp_name="tensorboard", log_dir=str(out_dir))
    from torchrl.record.loggers import WandbLogger

    return WandbLogger(
        exp_name=run_name,
        save_dir=str(out_dir),
        project=cfg.project,
        offline=cfg.wandb_mode != "online",
    )


def _algo_config(cfg: DictConfig):
    return OmegaConf.to_object(cfg.algo)


def build_agent(cfg: DictConfig, env_cfg: DictConfig, device: str) -> tuple[Agent, EngineeringEnv]:
    """The agent of ``cfg`` and its batched training env (seeded from ``cfg.seed``)."""
    algo_cfg = _algo_config(cfg)
    train_env = build_env(
        env_cfg,
        batch_size=algo_cfg.num_envs,
        seed=derive_seed(cfg.seed, "train"),
        device=device,
    )
    try:
        agent = make_agent(cfg.algo.name, train_env, algo_cfg, device=device)
    except IncompatibleEnv as exc:
        raise ConfigError(str(exc)) from None
    return agent, train_env


def rebuild_agent(run_cfg: DictConfig, payload: dict[str, Any], *, device: str):
    """Rebuild a saved agent (and a batch-1 env of its plant) from a checkpoint payload."""
    env_cfg = OmegaConf.create(payload["env_config"])
    agent, _ = build_agent(run_cfg, env_cfg, device)
    try:
        agent.load_state_dict(payload["agent"])
        agent.load_extra_state(payload["extra"])
    except (RuntimeError, KeyError, ValueError) as exc:
        raise ConfigError(
            f"checkpoint does not match algo={agent.name}: {str(exc).splitlines()[0]}"
        ) from None
    return agent, build_env(env_cfg, batch_size=1, device=device)


def run(cfg: DictConfig, out_dir: str | Path | None = None) -> dict[str, Any]:
    """Train the agent of ``cfg`` and write the paired comparison into ``out_dir``.

    Returns the ``results.json`` content.
    """
    wall_start = time.perf_counter()
    out_dir = Path(out_dir) if out_dir is not None else run_dir()
    out_dir.mkdir(parents=True, exist_ok=True)
    device = cfg.device
    torch.set_num_threads(cfg.threads)
    seed_everything(cfg.seed)

    # Create the envs
    env_cfg = env_config_for(cfg)
    if env_cfg is not cfg.env:
        print(
            f"note: algo={cfg.algo.name} needs discrete actions: training on "
            f"env.action_mode=discrete (flow rates {list(env_cfg.flow_rates)})"
        )
    agent, train_env = build_agent(cfg, env_cfg, device)
    eval_env = build_env(env_cfg, batch_size=1, device=device)
    resolved = OmegaConf.to_container(cfg, resolve=True)
    resolved["env"] = OmegaConf.to_container(env_cfg, resolve=True)
    (out_dir / "config.yaml").write_text(OmegaConf.to_yaml(resolved))

    # Baselines and optimum: once, on the periodic evaluation starts
    references = reference_policies(eval_env, tune_seed=cfg.tune_seed)
    periodic = evaluate(references, eval_env, cfg.periodic_eval_episodes, cfg.eval.seed)
    reference_returns = {n: float(r.returns.double().mean()) for n, r in periodic.results.items()}

    # Create the logger
    logger = make_logger(cfg.logger, out_dir, f"{eval_env.name}_{agent.name}_seed{cfg.seed}")

    def checkpoint(state: TrainState) -> None:
        save_checkpoint(
            out_dir / CHECKPOINT_NAME,
            {
                "agent": agent.state_dict(),
                "extra": agent.extra_state(),
                "train": {"frames": state.frames, "batches": state.batches, "wall_s": state.wall_s},
                "history": state.history,
                "config": OmegaConf.to_container(cfg, resolve=True),
                "env_config": OmegaConf.to_container(env_cfg, resolve=True),
                "env": eval_env.name,
                "algo": agent.name,
            },
        )

    # Train
    algo = cfg.algo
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
        checkpoint_interval=cfg.checkpoint_interval or algo.eval_interval,
        on_checkpoint=checkpoint,
        progress=cfg.progress,
    )

    # Final comparison on the standard evaluation set
    policies = {**references, agent.name: agent.eval_policy}
    evaluation = evaluate(
        policies, eval_env, cfg.eval.episodes, cfg.eval.seed, keep_trajectories=cfg.eval.plots
    )
    if cfg.eval.plots:
        from rl4eng.plots import plot_learning_curve

        plot_learning_curve(
            state.history,
            out_dir / "learning_curve.png",
            baselines={n: v for n, v in reference_returns.items() if n != "optimal"},
            optimum=reference_returns.get("optimal"),
            title=f"{agent.name} on {eval_env.name} (seed {cfg.seed}): periodic evaluation "
            f"on {cfg.periodic_eval_episodes} starts",
        )
    header = {
        "env": eval_env.name,
        "algo": agent.name,
        "seed": int(cfg.seed),
        "env_params": resolved["env"],
        "train": {
            "frames": state.frames,
            "wall_s": state.wall_s,
            "fps": state.frames / max(state.wall_s, 1e-9),
            "episodes": len(state.episode_returns),
        },
        "history": state.history,
        "periodic_eval": {"episodes": cfg.periodic_eval_episodes, "references": reference_returns},
    }
    results = write_outputs(
        out_dir, eval_env, evaluation, header, policies=policies, plots=cfg.eval.plots
    )
    if logger is not None:
        final = results["policies"][agent.name]
        logger.log_scalar("final/return", final["return_mean"], step=state.frames)
        if final["score"] is not None:
            logger.log_scalar("final/score", final["score"], step=state.frames)
    print(comparison_table(eval_env.name, results["policies"]))
    total = time.perf_counter() - wall_start
    print(f"run folder: {out_dir}")
    print(f"trained {state.frames:,} frames in {state.wall_s:.1f} s; whole run {total:.1f} s")
    return results


def _train_job(cfg: DictConfig) -> float | None:
    """One Hydra job: :func:`run`, returning the agent's score (what a sweeper maximises).

    A job that raises leaves ``failed.json`` (the error, its traceback, the job's overrides) in its
    run folder, and never a ``results.json``. Under multirun (``-m``) it then returns ``None``, so
    the launcher goes on with the other jobs and an Optuna sweep records a failed trial; a single
    run ends with a one-line error and a non-zero exit status (2 for a config error).
    """
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    try:
        results = run(cfg)
    except Exception as exc:
        if not HydraConfig.initialized():  # a plain call, outside Hydra: nowhere to record it
            raise
        hydra_cfg = HydraConfig.get()
        out_dir = Path(hydra_cfg.runtime.output_dir)
        multirun = hydra_cfg.mode == RunMode.MULTIRUN
        lines = str(exc).strip().splitlines()
        error = f"{type(exc).__name__}: {lines[0]}" if lines else type(exc).__name__
        overrides = list(hydra_cfg.overrides.task)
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
    # The objective a Hydra sweeper (Optuna) maximises: the agent's score on the evaluation set.
    return results["policies"][results["algo"]]["score"]


def main() -> None:
    """Entry point of ``python -m rl4eng.train``."""
    run_hydra(_train_job, config_name="config")


register_validator("config", validate)

if __name__ == "__main__":
    sys.exit(main())
