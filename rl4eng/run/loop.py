"""The one training loop shared by every agent: a loop plus hooks.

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
hook
    what acts at the loop's fixed points (:class:`Hook`: ``start``, ``after_batch``, ``end``):
    the periodic evaluation (:class:`PeriodicEvaluation`), the best policy's keeper
    (:class:`KeepBest`, with ``algo.keep_best``), the metrics logger (:class:`MetricsLog`), the
    progress bar (:class:`ProgressBar`) and the checkpoints (:class:`Checkpointing`), in that
    order. TorchRL's ``Trainer`` has the same pattern (``register_op``) but owns the
    optimisation step (one loss module, one optimiser schedule), where our agents own their
    updates (PPO epochs, DQN replay, Q-tables): the loop is ours, its collector, checkpoint RNG
    state and loggers are TorchRL's.

Stopping and resuming: a checkpoint is taken at the end of a batch, and holds, besides the
agent, everything that decides what the loop does next (``TrainState.loop``, see
:meth:`Loop.snapshot`): the collector's counters and its carrier (the last observation it will
feed the policy), the training plants' state and their generator, the global RNGs (exploration,
the replay buffer's sampler), the replay buffer, the partial episode sums and each hook's
schedule (the next evaluation and checkpoint frames). A run continued from it collects the same
batches and makes the same updates as the run that was never stopped. ``stop`` (a
:class:`torchrl.checkpoint.StopOnSignal`) asks the loop to stop: it finishes the current batch,
the hooks checkpoint it, and the loop raises :class:`TrainingInterrupted`. A NaN or infinity in a
metric, a gradient (checked before every optimiser step) or a parameter raises
:class:`NonFiniteError` before any checkpoint of the broken state is taken.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDict
from torchrl.checkpoint import GlobalRNGState
from torchrl.collectors import Collector
from tqdm.auto import tqdm

from rl4eng.agents import Agent
from rl4eng.errors import NonFiniteError
from rl4eng.evaluate.harness import evaluate, score_against
from rl4eng.plants import plant_of
from rl4eng.plants.env import EngineeringEnv

__all__ = [
    "Checkpointing",
    "Hook",
    "KeepBest",
    "Loop",
    "MetricsLog",
    "NonFiniteError",
    "PeriodicEvaluation",
    "ProgressBar",
    "TrainState",
    "TrainingInterrupted",
]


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


# ----------------------------------------------------------------------------------- the loop
class Loop:
    """Train ``agent`` on ``train_env`` until ``total_frames`` frames have been collected.

    Args:
        agent: the agent (its ``collection_policy`` runs in the collector).
        train_env: batched training env (``num_envs`` plants, training seed stream).
        total_frames: training budget in frames.
        hooks: what acts at the loop's fixed points, called in this order.
        state: progress to continue from (resume: with its ``loop`` state the run goes on
            exactly; the agent must already hold the checkpoint's weights), or ``None``.
        stop: an object whose ``requested`` turns true to stop at the end of the current batch
            (:class:`torchrl.checkpoint.StopOnSignal`; its ``signal_name`` names the reason).
    """

    def __init__(
        self,
        agent: Agent,
        train_env: EngineeringEnv,
        *,
        total_frames: int,
        hooks: Sequence[Hook] = (),
        state: TrainState | None = None,
        stop=None,
    ) -> None:
        self.agent = agent
        self.train_env = train_env
        self.total_frames = int(total_frames)
        self.hooks = list(hooks)
        self.state = state or TrainState()
        self.stop = stop
        self.done = False  #: the budget is reached (set after each batch)
        self.batch_frames = 0  #: frames of the last batch
        self.collector: Collector | None = None
        self._stopping: bool | None = None
        # The running return of each plant's episode (not TorchRL's RewardSum transform: a
        # transform around the env would change the keys the collector hands the agents).
        self.episode_sum = torch.zeros(train_env.batch_size, device=agent.device)

    def stopping(self) -> bool:
        """Whether the loop is asked to stop at this batch's end: read once per batch (by the
        first hook that asks, else by the loop), so a request that arrives while the hooks
        checkpoint is the next batch's."""
        if self._stopping is None:
            self._stopping = self.stop is not None and bool(self.stop.requested)
        return self._stopping

    def run(self) -> TrainState:
        """The loop; returns the final progress.

        Raises:
            TrainingInterrupted: ``stop`` asked to stop (after the hooks checkpointed).
            NonFiniteError: a metric, gradient or parameter became NaN or infinite (no
                checkpoint of that state is taken).
        """
        state = self.state
        # Endless: the loop counts the frames and stops at the budget.
        self.collector = Collector(
            self.train_env,
            self.agent.collection_policy,
            frames_per_batch=self.agent.cfg.frames_per_batch,
            total_frames=-1,
            device=self.agent.device,
            auto_register_policy_transforms=False,
        )
        if state.loop is not None:
            # After the collector was built: building it resets the plants (and draws from
            # their generator), which the saved state overrides.
            self._restore(state.loop)
        start = time.perf_counter() - state.wall_s
        guard = _GradientGuard(self.agent)
        try:
            log: dict[str, float] = {}
            for hook in self.hooks:
                hook.start(self, log)
            if state.frames < self.total_frames:
                for batch in self.collector:
                    guard.frames = state.frames + batch.numel()
                    log = self._learn(batch)
                    state.wall_s = time.perf_counter() - start
                    log["time/fps"] = state.frames / max(state.wall_s, 1e-9)
                    self.done = state.frames >= self.total_frames
                    self._stopping = None
                    for hook in self.hooks:
                        hook.after_batch(self, log)
                    if self.done:
                        break
                    if self.stopping():
                        name = getattr(self.stop, "signal_name", None) or "stop"
                        raise TrainingInterrupted(name, state.frames, self.total_frames)
            state.wall_s = time.perf_counter() - start
            for hook in self.hooks:
                hook.end(self)
        finally:
            guard.remove()
            for hook in self.hooks:
                hook.close()
            self.collector.shutdown()
        return state

    def _learn(self, batch) -> dict[str, float]:
        """One update from ``batch``; its metrics as the ``train/`` log."""
        state, agent = self.state, self.agent
        state.frames += batch.numel()
        state.batches += 1
        self.batch_frames = batch.numel()
        # Update: the loop's only branch on the agent.
        if not agent.on_policy:
            agent.remember(batch)
        metrics = agent.update(batch, state.frames)
        _check_finite(agent, metrics, state.frames)
        finished = _finished_returns(batch, self.episode_sum)
        state.episode_returns.extend(finished)
        log = {f"train/{k}": v for k, v in metrics.items()}
        if finished:
            log["train/episode_return"] = sum(finished) / len(finished)
        return log

    def snapshot(self) -> dict[str, Any]:
        """What the loop needs, besides the agent and :class:`TrainState`, to go on exactly.

        A plain dict of tensors and Python scalars (``torch.load(weights_only=True)`` reads it
        back): the collector's counters and carrier, the plants' state, the global RNGs, the
        partial episode sums, the replay buffer and each hook's schedule.
        """
        counters = {
            k: v
            for k, v in self.collector.state_dict().items()
            # The policy's weights are the agent's (saved with it); the env has no TorchRL state.
            if k not in ("policy_state_dict", "env_state_dict")
        }
        buffer = self.agent.replay_buffer
        snapshot = {
            "collector": counters,
            "carrier": self.collector._carrier.to_dict(),
            "plant": self.train_env.get_plant_state(),
            "global_rng": GlobalRNGState().state_dict(),
            "episode_sum": self.episode_sum.clone(),
            "replay_buffer": None if buffer is None else buffer.state_dict(),
        }
        for hook in self.hooks:
            snapshot.update(hook.state_dict())
        return snapshot

    def _restore(self, loop: Mapping[str, Any]) -> None:
        """Put the state of :meth:`snapshot` back."""
        collector = self.collector
        collector.load_state_dict(dict(loop["collector"]), strict=False)
        # Workaround: Collector.load_state_dict restores the counters only, not the carrier (the
        # observation it feeds the policy next, and the trajectory ids); the fresh collector's
        # carrier comes from a reset of the plants. Put the saved one back, on the fresh
        # carrier's batch size and device, so the next batch starts from the plants' saved state.
        fresh = collector._carrier
        carrier = TensorDict(loop["carrier"], batch_size=fresh.batch_size, device=fresh.device)
        # (after a batch it also holds the policy's last outputs, which a fresh reset has not)
        if not set(fresh.keys(True, True)) <= set(carrier.keys(True, True)):
            raise ValueError(
                "the checkpoint's collector carrier does not match this env and policy"
            )
        collector._carrier = carrier
        self.train_env.set_plant_state(loop["plant"])
        self.episode_sum.copy_(loop["episode_sum"])
        buffer = self.agent.replay_buffer
        if buffer is not None and loop.get("replay_buffer") is not None:
            buffer.load_state_dict(loop["replay_buffer"])
        for hook in self.hooks:
            hook.load_state_dict(loop)
        # Last: building the agent and the collector drew from the global generators.
        GlobalRNGState().load_state_dict(loop["global_rng"])


# ---------------------------------------------------------------------------------- the hooks
class Hook:
    """What acts at the loop's fixed points; each method does nothing unless overridden.

    ``log`` is the batch's metrics (``train/``, ``time/``), to which a hook may add its own
    (``eval/``) for the hooks after it.
    """

    def start(self, loop: Loop, log: dict[str, float]) -> None:
        """Before the first batch (of this process: a resumed run starts here too)."""

    def after_batch(self, loop: Loop, log: dict[str, float]) -> None:
        """After each batch's update."""

    def end(self, loop: Loop) -> None:
        """After the last batch, when the budget is reached."""

    def close(self) -> None:
        """Always, last: however the loop ended."""

    def state_dict(self) -> dict[str, Any]:
        """This hook's part of the loop's snapshot (plain data)."""
        return {}

    def load_state_dict(self, saved: Mapping[str, Any]) -> None:
        """Inverse of :meth:`state_dict` (``saved``: the whole snapshot)."""


def _next_multiple(frames: int, interval: int) -> int:
    if interval <= 0:
        return 1 << 62
    return (frames // interval + 1) * interval


class _Scheduled(Hook):
    """A hook that acts every ``interval`` frames; its next frame is in the snapshot as ``key``."""

    key = ""

    def __init__(self, interval: int) -> None:
        self.interval = int(interval)
        self.next: int | None = None

    def start(self, loop: Loop, log: dict[str, float]) -> None:
        if self.next is None:
            self.next = _next_multiple(loop.state.frames, self.interval)

    def due(self, loop: Loop) -> bool:
        """Whether the hook is due now; moves its schedule on when it is."""
        if self.interval <= 0 or loop.state.frames < self.next:
            return False
        self.next = _next_multiple(loop.state.frames, self.interval)
        return True

    def state_dict(self) -> dict[str, Any]:
        name = self.key.removeprefix("next_")
        return {self.key: int(self.next), f"{name}_interval": self.interval}

    def load_state_dict(self, saved: Mapping[str, Any]) -> None:
        # The saved schedule, unless the resume changed the interval (then the new one from here).
        name = self.key.removeprefix("next_")
        if saved.get(f"{name}_interval", self.interval) == self.interval:
            self.next = int(saved[self.key])


class PeriodicEvaluation(_Scheduled):
    """The agent's deterministic policy on a small fixed set of evaluation starts.

    Before the first batch (frame 0: the untrained agent), every ``interval`` frames and at the
    end, on the first ``episodes`` starts of the validation stream of ``seed`` (never the final
    evaluation's starts). Each point goes into ``state.history``, scored against
    ``reference_returns`` (baseline/optimum name -> mean return on the same starts, computed
    once by the caller).
    """

    key = "next_eval"

    def __init__(
        self,
        eval_env: EngineeringEnv,
        *,
        interval: int,
        episodes: int,
        seed: int,
        reference_returns: Mapping[str, float],
    ) -> None:
        super().__init__(interval)
        self.eval_env = eval_env
        self.episodes = episodes
        self.seed = seed
        self.reference_returns = reference_returns
        self.reference = plant_of(eval_env).reference

    def start(self, loop: Loop, log: dict[str, float]) -> None:
        super().start(loop, log)
        if loop.state.frames == 0 and not loop.state.history:
            # The learning curve starts at frame 0 (a resumed run has this point already).
            log.update(self._evaluate(loop))

    def after_batch(self, loop: Loop, log: dict[str, float]) -> None:
        if loop.done or self.due(loop):
            log.update(self._evaluate(loop))
            self.next = _next_multiple(loop.state.frames, self.interval)

    def _evaluate(self, loop: Loop) -> dict[str, float]:
        agent = loop.agent
        result = evaluate(
            {agent.name: agent.eval_policy},
            self.eval_env,
            self.episodes,
            self.seed,
            stream="validation",
        )
        ret = float(result.results[agent.name].returns.double().mean())
        point = {"frames": loop.state.frames, "eval_return": ret}
        score = score_against(ret, self.reference_returns, self.reference)
        if score is not None:
            point["eval_score"] = score
        loop.state.history.append(point)
        log = {"eval/return": ret}
        if score is not None:
            log["eval/score"] = score
        return log


class KeepBest(Hook):
    """Keeps the agent's weights at its best periodic evaluation; loads them back at the end.

    After each point :class:`PeriodicEvaluation` adds to ``state.history`` (it comes before this
    hook), the agent's ``state_dict`` is copied if the point's mean validation return is the best
    so far (the later of equals). At the end of training the copy goes back into the agent, so
    the final evaluation, the last checkpoint and ``evaluate checkpoint=`` judge that policy,
    chosen on the validation starts only. The checkpoints taken before the end hold the
    training's own weights (a resume goes on from them) and this hook's copy in the loop state.
    ``state.history``'s chosen point is marked ``"kept": True`` at the end.
    """

    def __init__(self) -> None:
        self.best: dict[str, Any] | None = None  # frames, eval_return, agent (its weights)
        self.seen = 0  # points of the history already compared

    def start(self, loop: Loop, log: dict[str, float]) -> None:
        self._compare(loop)

    def after_batch(self, loop: Loop, log: dict[str, float]) -> None:
        self._compare(loop)

    def _compare(self, loop: Loop) -> None:
        history = loop.state.history
        for point in history[self.seen :]:
            if point["frames"] != loop.state.frames:
                continue  # not this agent's weights (a history from elsewhere)
            ret = float(point["eval_return"])
            if self.best is None or ret >= self.best["eval_return"]:
                weights = {k: v.detach().clone() for k, v in loop.agent.state_dict().items()}
                self.best = {"frames": int(point["frames"]), "eval_return": ret, "agent": weights}
        self.seen = len(history)

    def end(self, loop: Loop) -> None:
        if self.best is None:
            return
        loop.agent.load_state_dict(self.best["agent"])
        for point in loop.state.history:
            point.pop("kept", None)
            if point["frames"] == self.best["frames"]:
                point["kept"] = True

    def state_dict(self) -> dict[str, Any]:
        return {"keep_best": self.best, "keep_best_seen": self.seen}

    def load_state_dict(self, saved: Mapping[str, Any]) -> None:
        if "keep_best_seen" in saved:
            self.best, self.seen = saved["keep_best"], int(saved["keep_best_seen"])


class MetricsLog(Hook):
    """Writes each batch's metrics to a TorchRL logger (``train/``, ``eval/``, ``time/``)."""

    def __init__(self, logger) -> None:
        self.logger = logger

    def start(self, loop: Loop, log: dict[str, float]) -> None:
        self.after_batch(loop, log)

    def after_batch(self, loop: Loop, log: dict[str, float]) -> None:
        if self.logger is None:
            return
        for key, value in log.items():
            if value is not None and math.isfinite(value):
                self.logger.log_scalar(key, float(value), step=loop.state.frames)


class ProgressBar(Hook):
    """A tqdm bar over the frames, with the frame rate and the last evaluation's return."""

    def __init__(self, *, enabled: bool = True) -> None:
        self.enabled = enabled
        self.bar = None
        self.eval_return: float | None = None

    def start(self, loop: Loop, log: dict[str, float]) -> None:
        self.bar = tqdm(
            total=loop.total_frames,
            initial=loop.state.frames,
            unit="frame",
            unit_scale=True,
            disable=not self.enabled,
            desc=f"{loop.agent.name} on {loop.train_env.name}",
            dynamic_ncols=True,
        )
        history = loop.state.history
        self.eval_return = log.get("eval/return", history[-1]["eval_return"] if history else None)

    def after_batch(self, loop: Loop, log: dict[str, float]) -> None:
        self.bar.update(loop.batch_frames)
        self.eval_return = log.get("eval/return", self.eval_return)
        postfix = {"fps": f"{log['time/fps']:,.0f}"}
        if self.eval_return is not None:
            postfix["eval_return"] = f"{self.eval_return:.3f}"
        self.bar.set_postfix(postfix, refresh=False)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


class Checkpointing(_Scheduled):
    """Calls ``save(state)`` (its ``loop`` snapshot set) every ``interval`` frames, when the loop
    is asked to stop, and at the end."""

    key = "next_checkpoint"

    def __init__(self, interval: int, save: Callable[[TrainState], None]) -> None:
        super().__init__(interval)
        self.save = save

    def after_batch(self, loop: Loop, log: dict[str, float]) -> None:
        if loop.done:
            return  # the end checkpoints
        stopping = loop.stopping()
        if self.due(loop) or stopping:
            self._save(loop)

    def end(self, loop: Loop) -> None:
        self._save(loop)

    def _save(self, loop: Loop) -> None:
        loop.state.loop = loop.snapshot()
        try:
            self.save(loop.state)
        finally:
            loop.state.loop = None  # the snapshot holds the replay buffer: do not keep it alive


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
