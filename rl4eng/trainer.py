"""The one training loop shared by every agent.

Vocabulary:

frame
    one plant-step: one transition of one plant. Budgets and intervals are counted in frames.
batch
    what TorchRL's ``Collector`` returns from one collection: ``num_envs`` plants stepped
    ``steps_per_batch`` times (``num_envs * steps_per_batch`` frames), with partial resets of the
    plants whose episode ended.
update
    what the agent learns from one batch: on-policy agents (PPO, tabular Q-learning) learn from
    the batch itself; off-policy agents (DQN) first have the batch added to their replay buffer
    and learn from samples of it. This is the loop's only branch on the agent.
evaluation
    every ``eval_interval`` frames, the agent's deterministic policy runs on a small fixed set of
    evaluation starts (the first ``periodic_episodes`` of the standard evaluation stream); the
    baselines' and the optimum's returns on the same starts are computed once, so the learning
    curve is read against them.

The loop logs through a TorchRL logger (``train/``, ``eval/``, ``time/`` namespaces), shows a
progress bar, and calls ``on_checkpoint`` every ``checkpoint_interval`` frames and at the end.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from torchrl.collectors import Collector
from tqdm.auto import tqdm

from rl4eng.agents import Agent
from rl4eng.envs import EngineeringEnv
from rl4eng.evaluate import evaluate

__all__ = ["TrainState", "train"]


@dataclass
class TrainState:
    """Progress of a training run (what a checkpoint needs besides the agent)."""

    frames: int = 0
    batches: int = 0
    wall_s: float = 0.0
    history: list[dict[str, Any]] = field(default_factory=list)
    episode_returns: list[float] = field(default_factory=list)


class NonFiniteError(RuntimeError):
    """A loss or parameter became NaN or infinite during training."""


def _log(logger, metrics: Mapping[str, float], step: int) -> None:
    if logger is None:
        return
    for key, value in metrics.items():
        if value is not None and math.isfinite(value):
            logger.log_scalar(key, float(value), step=step)


def train(
    agent: Agent,
    train_env: EngineeringEnv,
    eval_env: EngineeringEnv,
    *,
    total_frames: int,
    eval_interval: int,
    eval_seed: int,
    periodic_episodes: int,
    reference_returns: Mapping[str, float],
    logger=None,
    state: TrainState | None = None,
    checkpoint_interval: int = 0,
    on_checkpoint: Callable[[TrainState], None] | None = None,
    progress: bool = True,
) -> TrainState:
    """Train ``agent`` on ``train_env`` until ``total_frames`` frames have been collected.

    Args:
        agent: the agent (its ``collection_policy`` runs in the collector).
        train_env: batched training env (``num_envs`` plants, training seed stream).
        eval_env: an env of the same plant for periodic evaluation.
        total_frames: training budget in frames.
        eval_interval: frames between periodic evaluations (0: only at the end).
        eval_seed: seed of the evaluation starts (the standard evaluation stream).
        periodic_episodes: episodes of each periodic evaluation.
        reference_returns: baseline/optimum name -> mean return on the same periodic starts.
        logger: a TorchRL logger, or ``None``.
        state: progress to continue from (resume), or ``None`` for a fresh run.
        checkpoint_interval: frames between checkpoints (0: at every evaluation).
        on_checkpoint: called with the state when a checkpoint is due, and at the end.
        progress: show the tqdm progress bar.
    """
    state = state or TrainState()
    frames_per_batch = agent.cfg.frames_per_batch
    remaining = total_frames - state.frames
    # Create collector
    collector = Collector(
        train_env,
        agent.collection_policy,
        frames_per_batch=frames_per_batch,
        total_frames=max(remaining, frames_per_batch),
        device=agent.device,
        auto_register_policy_transforms=False,
    )
    score_ref = reference_returns.get(train_env.reference_policy)
    score_opt = reference_returns.get("optimal")

    def periodic_eval() -> dict[str, float]:
        result = evaluate({agent.name: agent.eval_policy}, eval_env, periodic_episodes, eval_seed)
        ret = float(result.results[agent.name].returns.double().mean())
        point = {"frames": state.frames, "eval_return": ret}
        if score_ref is not None and score_opt is not None and score_opt != score_ref:
            point["eval_score"] = (ret - score_ref) / (score_opt - score_ref)
        state.history.append(point)
        return point

    bar = tqdm(
        total=total_frames,
        initial=state.frames,
        unit="frame",
        unit_scale=True,
        disable=not progress,
        desc=f"{agent.name} on {train_env.name}",
        dynamic_ncols=True,
    )
    next_eval = _next_multiple(state.frames, eval_interval)
    next_checkpoint = _next_multiple(state.frames, checkpoint_interval)
    start = time.perf_counter() - state.wall_s
    last_eval = state.history[-1] if state.history else None
    episode_sum = torch.zeros(train_env.batch_size, device=agent.device)
    try:
        for batch in collector:
            if state.frames >= total_frames:
                break
            state.frames += batch.numel()
            state.batches += 1
            # Update: the loop's only branch on the agent.
            if agent.on_policy:
                metrics = agent.update(batch, state.frames)
            else:
                agent.replay_buffer.extend(batch.reshape(-1))
                metrics = agent.update(batch, state.frames)
            _check_finite(agent, metrics, state.frames)
            finished = _finished_returns(batch, episode_sum)
            state.episode_returns.extend(finished)
            state.wall_s = time.perf_counter() - start
            log = {f"train/{k}": v for k, v in metrics.items()}
            if finished:
                log["train/episode_return"] = sum(finished) / len(finished)
            log["time/fps"] = state.frames / max(state.wall_s, 1e-9)
            done_training = state.frames >= total_frames
            if done_training or (eval_interval > 0 and state.frames >= next_eval):
                last_eval = periodic_eval()
                log["eval/return"] = last_eval["eval_return"]
                if "eval_score" in last_eval:
                    log["eval/score"] = last_eval["eval_score"]
                next_eval = _next_multiple(state.frames, eval_interval)
            _log(logger, log, state.frames)
            bar.update(batch.numel())
            postfix = {"fps": f"{log['time/fps']:,.0f}"}
            if last_eval is not None:
                postfix["eval_return"] = f"{last_eval['eval_return']:.3f}"
            bar.set_postfix(postfix, refresh=False)
            due = checkpoint_interval > 0 and state.frames >= next_checkpoint
            if on_checkpoint is not None and not done_training and due:
                on_checkpoint(state)
                next_checkpoint = _next_multiple(state.frames, checkpoint_interval)
            if done_training:
                break
    finally:
        bar.close()
        collector.shutdown()
    state.wall_s = time.perf_counter() - start
    if on_checkpoint is not None:
        on_checkpoint(state)
    return state


def _next_multiple(frames: int, interval: int) -> int:
    if interval <= 0:
        return 1 << 62
    return (frames // interval + 1) * interval


def _finished_returns(batch, episode_sum: torch.Tensor) -> list[float]:
    """Returns of the episodes that ended in ``batch``; ``episode_sum`` carries partial sums."""
    reward = batch["next", "reward"][..., 0]
    done = batch["next", "done"][..., 0]
    finished = []
    for t in range(reward.shape[-1]):
        episode_sum += reward[..., t]
        ended = done[..., t]
        if bool(ended.any()):
            finished.extend(episode_sum[ended].tolist())
            episode_sum[ended] = 0.0
    return finished


def _check_finite(agent: Agent, metrics: Mapping[str, float], frames: int) -> None:
    for key, value in metrics.items():
        if value is not None and not math.isfinite(value):
            raise NonFiniteError(f"{key} became {value} at frame {frames}")
    for name, param in agent.named_parameters():
        if not bool(torch.isfinite(param).all()):
            raise NonFiniteError(f"parameter {name} became non-finite at frame {frames}")
