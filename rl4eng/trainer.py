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
    before the first batch (frame 0: the untrained agent), every ``eval_interval`` frames and at
    the end, the agent's deterministic policy runs on a small fixed set of evaluation starts (the
    first ``periodic_episodes`` of the standard evaluation stream); the baselines' and the
    optimum's returns on the same starts are computed once, so the learning curve is read against
    them.

The loop logs through a TorchRL logger (``train/``, ``eval/``, ``time/`` namespaces), shows a
progress bar, and calls ``on_checkpoint`` every ``checkpoint_interval`` frames and at the end.

Stopping and resuming: a checkpoint is taken at the end of a batch, and holds, besides the
agent, everything that decides what the loop does next (``TrainState.loop``, see
:func:`loop_state`): the collector's counters and its carrier (the last observation it will feed
the policy), the training plants' state and their generator, the global RNGs (exploration, the
replay buffer's sampler), the replay buffer, the partial episode sums and the next evaluation and
checkpoint frames. A run continued from it collects the same batches and makes the same updates
as the run that was never stopped. ``stop`` (a :class:`torchrl.checkpoint.StopOnSignal`) asks the
loop to stop: it finishes the current batch, calls ``on_checkpoint`` and raises
:class:`TrainingInterrupted`. A NaN or infinity in a metric, a gradient (checked before every
optimiser step) or a parameter raises :class:`NonFiniteError` before any checkpoint of the broken
state is taken.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDict
from torchrl.checkpoint import GlobalRNGState
from torchrl.collectors import Collector
from tqdm.auto import tqdm

from rl4eng.agents import Agent
from rl4eng.errors import NonFiniteError
from rl4eng.evaluate import evaluate, score_against
from rl4eng.plants import plant_of
from rl4eng.plants.env import EngineeringEnv

__all__ = ["NonFiniteError", "TrainState", "TrainingInterrupted", "loop_state", "train"]


@dataclass
class TrainState:
    """Progress of a training run (what a checkpoint needs besides the agent)."""

    frames: int = 0
    batches: int = 0
    wall_s: float = 0.0
    history: list[dict[str, Any]] = field(default_factory=list)
    episode_returns: list[float] = field(default_factory=list)
    #: the loop's runtime state at the last checkpoint (see :func:`loop_state`): set by the loop
    #: before each ``on_checkpoint`` call; given back through ``state`` it makes the loop go on
    #: exactly where it stopped. ``None``: a fresh start.
    loop: dict[str, Any] | None = field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict[str, Any]:
        """The progress as plain data (checkpoint payload), without the loop state."""
        return {
            "frames": self.frames,
            "batches": self.batches,
            "wall_s": self.wall_s,
            "history": self.history,
            "episode_returns": self.episode_returns,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], loop: dict[str, Any] | None = None) -> TrainState:
        """Inverse of :meth:`to_dict`."""
        return cls(
            frames=int(data["frames"]),
            batches=int(data["batches"]),
            wall_s=float(data["wall_s"]),
            history=[dict(h) for h in data.get("history", [])],
            episode_returns=[float(r) for r in data.get("episode_returns", [])],
            loop=loop,
        )


class TrainingInterrupted(Exception):
    """The loop stopped on a signal at the end of a batch (after ``on_checkpoint``).

    ``frames``: where the run stopped; ``checkpoint``: the file to resume from, where known.
    """

    def __init__(
        self, signal_name: str, frames: int, total_frames: int, checkpoint: Any = None
    ) -> None:
        super().__init__(f"{signal_name} at frame {frames} of {total_frames}")
        self.signal_name = signal_name
        self.frames = frames
        self.total_frames = total_frames
        self.checkpoint = checkpoint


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
    stop=None,
) -> TrainState:
    """Train ``agent`` on ``train_env`` until ``total_frames`` frames have been collected.

    Args:
        agent: the agent (its ``collection_policy`` runs in the collector).
        train_env: batched training env (``num_envs`` plants, training seed stream).
        eval_env: an env of the same plant for periodic evaluation.
        total_frames: training budget in frames.
        eval_interval: frames between periodic evaluations (0: only at the end).
        eval_seed: seed of the periodic evaluation starts (their validation stream, never the
            final evaluation's starts).
        periodic_episodes: episodes of each periodic evaluation.
        reference_returns: baseline/optimum name -> mean return on the same periodic starts.
        logger: a TorchRL logger, or ``None``.
        state: progress to continue from (resume: with its ``loop`` state the run goes on
            exactly; the agent must already hold the checkpoint's weights), or ``None``.
        checkpoint_interval: frames between checkpoints (0: at every evaluation).
        on_checkpoint: called with the state (its ``loop`` set) when a checkpoint is due, when
            ``stop`` asks to stop, and at the end.
        progress: show the tqdm progress bar.
        stop: an object whose ``requested`` turns true to stop at the end of the current batch
            (:class:`torchrl.checkpoint.StopOnSignal`; its ``signal_name`` names the reason).

    Raises:
        TrainingInterrupted: ``stop`` asked to stop (after the checkpoint was taken).
        NonFiniteError: a metric, gradient or parameter became NaN or infinite (no checkpoint of
            that state is taken).
    """
    state = state or TrainState()
    frames_per_batch = agent.cfg.frames_per_batch
    # Create collector: endless; the loop counts the frames and stops at the budget.
    collector = Collector(
        train_env,
        agent.collection_policy,
        frames_per_batch=frames_per_batch,
        total_frames=-1,
        device=agent.device,
        auto_register_policy_transforms=False,
    )
    reference = plant_of(train_env).reference

    def periodic_eval() -> dict[str, float]:
        result = evaluate(
            {agent.name: agent.eval_policy},
            eval_env,
            periodic_episodes,
            eval_seed,
            stream="validation",
        )
        ret = float(result.results[agent.name].returns.double().mean())
        point = {"frames": state.frames, "eval_return": ret}
        score = score_against(ret, reference_returns, reference)
        if score is not None:
            point["eval_score"] = score
        state.history.append(point)
        return point

    next_eval = _next_multiple(state.frames, eval_interval)
    next_checkpoint = _next_multiple(state.frames, checkpoint_interval)
    # The running return of each plant's episode (not TorchRL's RewardSum transform: a transform
    # around the env would change the keys the collector hands the agents and the checkpoint).
    episode_sum = torch.zeros(train_env.batch_size, device=agent.device)
    if state.loop is not None:
        # After the collector was built: building it resets the plants (and draws from their
        # generator), which the saved state overrides.
        saved_eval, saved_checkpoint = _restore_loop(
            state.loop, collector, train_env, agent, episode_sum
        )
        # The saved schedule, unless the resume changed an interval (then the new one from here).
        if state.loop.get("eval_interval", eval_interval) == eval_interval:
            next_eval = saved_eval
        if state.loop.get("checkpoint_interval", checkpoint_interval) == checkpoint_interval:
            next_checkpoint = saved_checkpoint

    def checkpoint() -> None:
        state.loop = loop_state(
            collector,
            train_env,
            agent,
            episode_sum,
            next_eval=next_eval,
            next_checkpoint=next_checkpoint,
        )
        state.loop.update(eval_interval=eval_interval, checkpoint_interval=checkpoint_interval)
        try:
            on_checkpoint(state)
        finally:
            state.loop = None  # the snapshot holds the replay buffer: do not keep it alive

    bar = tqdm(
        total=total_frames,
        initial=state.frames,
        unit="frame",
        unit_scale=True,
        disable=not progress,
        desc=f"{agent.name} on {train_env.name}",
        dynamic_ncols=True,
    )
    start = time.perf_counter() - state.wall_s
    last_eval = state.history[-1] if state.history else None
    guard = _GradientGuard(agent)
    try:
        if state.frames == 0 and not state.history:
            # The untrained agent: the learning curve starts at frame 0. (A resumed run has
            # this point in its saved history already.)
            last_eval = periodic_eval()
            _log(logger, _eval_log(last_eval), 0)
        if state.frames < total_frames:
            for batch in collector:
                state.frames += batch.numel()
                state.batches += 1
                guard.frames = state.frames
                # Update: the loop's only branch on the agent.
                if agent.on_policy:
                    metrics = agent.update(batch, state.frames)
                else:
                    agent.remember(batch)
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
                    log.update(_eval_log(last_eval))
                    next_eval = _next_multiple(state.frames, eval_interval)
                _log(logger, log, state.frames)
                bar.update(batch.numel())
                postfix = {"fps": f"{log['time/fps']:,.0f}"}
                if last_eval is not None:
                    postfix["eval_return"] = f"{last_eval['eval_return']:.3f}"
                bar.set_postfix(postfix, refresh=False)
                if done_training:
                    break
                due = checkpoint_interval > 0 and state.frames >= next_checkpoint
                stopping = stop is not None and stop.requested
                if due:
                    next_checkpoint = _next_multiple(state.frames, checkpoint_interval)
                if on_checkpoint is not None and (due or stopping):
                    checkpoint()
                if stopping:
                    raise TrainingInterrupted(
                        getattr(stop, "signal_name", None) or "stop", state.frames, total_frames
                    )
        state.wall_s = time.perf_counter() - start
        if on_checkpoint is not None:
            checkpoint()
    finally:
        guard.remove()
        bar.close()
        collector.shutdown()
    return state


def _eval_log(point: Mapping[str, Any]) -> dict[str, float]:
    """The logged metrics of one periodic evaluation point."""
    log = {"eval/return": point["eval_return"]}
    if "eval_score" in point:
        log["eval/score"] = point["eval_score"]
    return log


def loop_state(
    collector: Collector,
    train_env: EngineeringEnv,
    agent: Agent,
    episode_sum: torch.Tensor,
    *,
    next_eval: int,
    next_checkpoint: int,
) -> dict[str, Any]:
    """What the loop needs, besides the agent and :class:`TrainState`, to go on exactly.

    A plain dict of tensors and Python scalars (``torch.load(weights_only=True)`` reads it back).
    """
    counters = {
        k: v
        for k, v in collector.state_dict().items()
        # The policy's weights are the agent's (saved with it); the env has no TorchRL state.
        if k not in ("policy_state_dict", "env_state_dict")
    }
    buffer = agent.replay_buffer
    return {
        "collector": counters,
        "carrier": collector._carrier.to_dict(),
        "plant": train_env.get_plant_state(),
        "global_rng": GlobalRNGState().state_dict(),
        "episode_sum": episode_sum.clone(),
        "next_eval": int(next_eval),
        "next_checkpoint": int(next_checkpoint),
        "replay_buffer": None if buffer is None else buffer.state_dict(),
    }


def _restore_loop(
    loop: Mapping[str, Any],
    collector: Collector,
    train_env: EngineeringEnv,
    agent: Agent,
    episode_sum: torch.Tensor,
) -> tuple[int, int]:
    """Put the state of :func:`loop_state` back; returns ``(next_eval, next_checkpoint)``."""
    collector.load_state_dict(dict(loop["collector"]), strict=False)
    # Workaround: Collector.load_state_dict restores the counters only, not the carrier (the
    # observation it feeds the policy next, and the trajectory ids); the fresh collector's
    # carrier comes from a reset of the plants. Put the saved one back, on the fresh carrier's
    # batch size and device, so the next batch starts from the plants' saved state.
    fresh = collector._carrier
    carrier = TensorDict(loop["carrier"], batch_size=fresh.batch_size, device=fresh.device)
    # (after a batch it also holds the policy's last outputs, which a fresh reset has not)
    if not set(fresh.keys(True, True)) <= set(carrier.keys(True, True)):
        raise ValueError("the checkpoint's collector carrier does not match this env and policy")
    collector._carrier = carrier
    train_env.set_plant_state(loop["plant"])
    episode_sum.copy_(loop["episode_sum"])
    if agent.replay_buffer is not None and loop.get("replay_buffer") is not None:
        agent.replay_buffer.load_state_dict(loop["replay_buffer"])
    # Last: building the agent and the collector drew from the global generators.
    GlobalRNGState().load_state_dict(loop["global_rng"])
    return int(loop["next_eval"]), int(loop["next_checkpoint"])


class _GradientGuard:
    """Checks every gradient before each optimiser step of the agent; raises NonFiniteError.

    A step pre-hook on the agent's optimisers, so a NaN or infinite gradient (after clipping,
    which does not remove them) is caught before it reaches the parameters.
    """

    def __init__(self, agent: Agent) -> None:
        self.frames = 0
        self.names = {id(p): n for n, p in agent.named_parameters()}
        optimizers = [] if agent.optimizer is None else [agent.optimizer]
        self.handles = [opt.register_step_pre_hook(self._check) for opt in optimizers]

    def _check(self, optimizer: torch.optim.Optimizer, args, kwargs) -> None:
        params = [p for g in optimizer.param_groups for p in g["params"] if p.grad is not None]
        if not params:
            return
        # max |g| per tensor propagates NaN and never overflows: one sync per step.
        peaks = torch.stack([p.grad.detach().abs().amax() for p in params])
        if bool(torch.isfinite(peaks).all()):
            return
        bad = next(i for i, v in enumerate(peaks.tolist()) if not math.isfinite(v))
        name = self.names.get(id(params[bad]), "a parameter")
        value = "nan" if math.isnan(peaks[bad]) else "inf"
        raise NonFiniteError(f"the gradient of {name} became {value} at frame {self.frames}")

    def remove(self) -> None:
        for handle in self.handles:
            handle.remove()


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
    # Parameters and floating buffers (a Q-table, target networks): one sync for all of them.
    tensors = [(n, t) for n, t in agent.named_parameters()]
    tensors += [(n, t) for n, t in agent.named_buffers() if t.is_floating_point()]
    if not tensors:
        return
    finite = torch.stack([torch.isfinite(t.detach()).all() for _, t in tensors])
    if bool(finite.all()):
        return
    name = tensors[int((~finite).nonzero()[0])][0]
    raise NonFiniteError(f"{name} became non-finite (NaN or inf) at frame {frames}")
