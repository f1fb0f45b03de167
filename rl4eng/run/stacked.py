"""``seeds=[0,1,2,3,4]`` trained together: one stacked agent, one batched env, one update.

The seeds' agents are built as each would be in a process of its own (under its own seed), then
trained as one :meth:`stack <rl4eng.agents.ppo.PPOAgent.stack>`: their networks' parameters
stacked (:class:`rl4eng.agents.stack.Stacked`), one collector over one batched env of
``seeds x plants`` training plants (seed ``i``'s are the ``i``-th ``plants`` of the batch), and
one optimiser step per minibatch for all of them. What is each seed's stays each seed's: its
weights, Adam moments, gradient clipping, advantage normalisation, minibatch frames, replay
buffer, learning curve, logs, checkpoints and run folder. What is drawn once for all, from
streams of the stack's own (seeded from its seeds), are the plants' random draws (starts,
noise) and the exploration noise of the collector's one policy call: a seed's result depends on
the seeds beside it, and the same command gives the same results.

Each seed's :class:`~rl4eng.run.Run` owns its folder as a run of its own, and its hooks (the
periodic evaluation, metrics log, checkpoints) see a view of the loop for their seed
(:class:`SeedView`); before them the stack's values are written back into the seed's agent, so a
checkpoint is the seed's as a single run writes it (``evaluate checkpoint=RUN/seed3`` reads it;
``resume=RUN`` restacks the seeds from theirs and goes on exactly).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig
from tensordict import TensorDict
from torchrl.checkpoint import GlobalRNGState, StopOnSignal
from torchrl.collectors import Collector

from rl4eng.agents import build_agent
from rl4eng.evaluate.harness import agent_result_name
from rl4eng.plants import build_env, evaluation_envs
from rl4eng.run import shared
from rl4eng.run.loop import (
    Hook,
    ProgressBar,
    TrainingInterrupted,
    TrainState,
    _check_finite,
    _finished_returns,
    _GradientGuard,
)
from rl4eng.run.run import Run
from rl4eng.seeding import derive_seed

__all__ = ["SeedView", "StackedLoop", "train_stacked"]


@dataclass
class _Seat:
    """One seed of the stack: its run, agent, plants and progress."""

    seed: int
    job: Run
    agent: Any
    train_env: Any
    eval_env: Any
    final_env: Any
    state: TrainState
    hooks: list[Hook]
    references: Mapping[str, float]


def train_stacked(pending: Sequence[tuple[int, Path, DictConfig]]) -> dict[int, dict[str, Any]]:
    """Train the seeds of ``pending`` (``(seed, run folder, run config)``) as one stack; their
    results by seed. All start fresh or continue from checkpoints at one frame."""
    loop_running = [False]

    def now(name: str) -> None:  # a signal outside the loop stops at once
        if not loop_running[0]:
            raise TrainingInterrupted(name, 0, 0)

    with contextlib.ExitStack() as stack:
        stop = stack.enter_context(StopOnSignal(on_request=now))
        seats = [
            _open_seat(stack, seed, folder, cfg, stop, first=i == 0)
            for i, (seed, folder, cfg) in enumerate(pending)
        ]
        agents = [seat.agent for seat in seats]
        agent = type(agents[0]).stack(agents, seats[0].train_env)
        loop = StackedLoop(agent, seats, stop=stop, plants=_stack_env(seats))
        total = agents[0].cfg.total_frames
        loop_running[0] = True
        with seats[0].job.training(total), _in_loop([s.job for s in seats]):
            loop.run()
        loop_running[0] = False
        for seat in seats:
            seat.job.trained_with = [s.seed for s in seats]
        return {seat.seed: _finish(seat) for seat in seats}


def _open_seat(stack: contextlib.ExitStack, seed, folder, cfg, stop, *, first: bool) -> _Seat:
    """A seed's run opened (its folder claimed, its checkpoint read), its agent built under its
    seed, its baselines' periodic returns (shared) and its hooks."""
    job = stack.enter_context(Run(cfg, folder, stop=stop))
    cfg = job.cfg
    agent, train_env = build_agent(cfg, job.env_cfg, device=cfg.device)
    job.read_plant(train_env)
    eval_env, final_env = evaluation_envs(train_env, job.env_cfg, device=cfg.device)
    state = job.start(agent, eval_env.name) or TrainState()
    periodic = shared.evaluated_references(
        eval_env,
        episodes=cfg.periodic_eval_episodes,
        stream="validation",
        tune_seed=cfg.tune_seed,
        seed=cfg.eval.seed,
    )
    references = {n: float(r.returns.double().mean()) for n, r in periodic.results.items()}
    hooks = job.hooks(agent, eval_env, references)
    if not first:  # one progress bar for the stack: the first seed's
        hooks = [h for h in hooks if not isinstance(h, ProgressBar)]
    return _Seat(int(seed), job, agent, train_env, eval_env, final_env, state, hooks, references)


def _stack_env(seats: Sequence[_Seat]):
    """The stack's training plants: one env of ``seeds x plants``, seeded from the seeds."""
    first = seats[0]
    cfg, plants = first.job.cfg, first.train_env.batch_size.numel()
    seeds = "-".join(str(seat.seed) for seat in seats)
    return build_env(
        first.job.env_cfg,
        batch_size=len(seats) * plants,
        seed=derive_seed(first.seed, f"train stack {seeds}"),
        device=cfg.device,
    )


def _finish(seat: _Seat) -> dict[str, Any]:
    """The seed's final evaluation (with its baselines, shared) and its run's write."""
    cfg, job = seat.job.cfg, seat.job
    name = agent_result_name(seat.agent.name, job.train_params)
    evaluation, policies = shared.evaluate_with_references(
        {name: seat.agent.eval_policy},
        seat.final_env,
        episodes=cfg.eval.episodes,
        keep_trajectories=cfg.eval.plots,
        tune_seed=cfg.tune_seed,
        seed=cfg.eval.seed,
    )
    return job.finish(seat.state, seat.final_env, evaluation, policies, seat.references, name)


@contextlib.contextmanager
def _in_loop(jobs: Sequence[Run]):
    for job in jobs:
        job.in_loop = True
    try:
        yield
    finally:
        for job in jobs:
            job.in_loop = False


class SeedView:
    """What a hook of one seed sees of the stacked loop: the attributes of a
    :class:`~rl4eng.run.loop.Loop` (its agent, plants, progress, schedule) for that seed."""

    def __init__(self, loop: StackedLoop, index: int, seat: _Seat) -> None:
        self._loop, self.index = loop, index
        self.agent, self.train_env, self.state = seat.agent, seat.train_env, seat.state
        self.hooks = seat.hooks
        self.total_frames = int(seat.agent.cfg.total_frames)
        self.done = False
        self.batch_frames = 0

    def stopping(self) -> bool:
        """Whether the stack is asked to stop at this batch's end (read once per batch)."""
        return self._loop.stopping()

    def snapshot(self) -> dict[str, Any]:
        """This seed's part of the loop's state, as :meth:`Loop.snapshot` writes it."""
        return self._loop.snapshot(self.index)


class StackedLoop:
    """The training loop of a stack (:meth:`rl4eng.run.loop.Loop.run`, for several seeds).

    Args:
        agent: the stacked agent (its batches are ``(seeds x plants, steps)``, seed-major).
        seats: each seed's run, single agent (written back from the stack before the seed's
            hooks), progress and hooks.
        stop: the signal handler whose ``requested`` stops the stack at a batch's end.
        plants: the stack's training env, ``seeds x plants`` plants.
    """

    def __init__(self, agent, seats: Sequence[_Seat], *, stop, plants) -> None:
        self.agent, self.seats, self.stop, self.plants = agent, list(seats), stop, plants
        self.views = [SeedView(self, i, seat) for i, seat in enumerate(self.seats)]
        self.per_seed = plants.batch_size.numel() // len(self.seats)
        self.episode_sum = torch.zeros(plants.batch_size, device=agent.device)
        self.collector: Collector | None = None
        self._stopping: bool | None = None

    def _rows(self, index: int) -> slice:
        """Seed ``index``'s plants in the stack's batch."""
        return slice(index * self.per_seed, (index + 1) * self.per_seed)

    def stopping(self) -> bool:
        if self._stopping is None:
            self._stopping = bool(self.stop.requested)
        return self._stopping

    def run(self) -> None:
        views, agent = self.views, self.agent
        seeds_frames = agent.cfg.frames_per_batch  # per seed
        self.collector = Collector(
            self.plants,
            agent.collection_policy,
            frames_per_batch=seeds_frames * len(views),
            total_frames=-1,
            device=agent.device,
            auto_register_policy_transforms=False,
        )
        if views[0].state.loop is not None:
            self._restore()
        start = time.perf_counter() - views[0].state.wall_s
        guard = _GradientGuard(agent)
        total = views[0].total_frames
        try:
            logs: list[dict[str, float]] = [{} for _ in views]
            for view, log in zip(views, logs, strict=True):
                for hook in view.hooks:
                    hook.start(view, log)
            if views[0].state.frames < total:
                for batch in self.collector:
                    guard.frames = views[0].state.frames + seeds_frames
                    logs = self._learn(batch, seeds_frames)
                    wall = time.perf_counter() - start
                    self._stopping = None
                    agent.unstack([view.agent for view in views])
                    for view, log in zip(views, logs, strict=True):
                        view.state.wall_s = wall
                        log["time/fps"] = view.state.frames / max(wall, 1e-9)
                        view.done = view.state.frames >= total
                        for hook in view.hooks:
                            hook.after_batch(view, log)
                    if views[0].done:
                        break
                    if self.stopping():
                        name = getattr(self.stop, "signal_name", None) or "stop"
                        raise TrainingInterrupted(name, views[0].state.frames, total)
            wall = time.perf_counter() - start
            for view in views:
                view.state.wall_s = wall
                for hook in view.hooks:
                    hook.end(view)
        finally:
            guard.remove()
            for view in views:
                for hook in view.hooks:
                    hook.close()
            self.collector.shutdown()

    def _learn(self, batch, seed_frames: int) -> list[dict[str, float]]:
        """One update of the stack; each seed's ``train/`` log."""
        views = self.views
        for view in views:
            view.state.frames += seed_frames
            view.state.batches += 1
            view.batch_frames = seed_frames
        if not self.agent.on_policy:
            self.agent.remember(batch)
        metrics = self.agent.update(batch, views[0].state.frames)
        seeds = [seat.seed for seat in self.seats]
        every = {f"{k} of seed {s}": m[i] for k, m in metrics.items() for i, s in enumerate(seeds)}
        _check_finite(self.agent, every, views[0].state.frames)
        logs = []
        for i, view in enumerate(views):
            rows = self._rows(i)
            finished = _finished_returns(batch[rows], self.episode_sum[rows])
            view.state.episode_returns.extend(finished)
            log = {f"train/{k}": m[i] for k, m in metrics.items()}
            if finished:
                log["train/episode_return"] = sum(finished) / len(finished)
            logs.append(log)
        return logs

    def snapshot(self, index: int) -> dict[str, Any]:
        """Seed ``index``'s loop state (see :meth:`rl4eng.run.loop.Loop.snapshot`)."""
        counters = {
            k: v
            for k, v in self.collector.state_dict().items()
            if k not in ("policy_state_dict", "env_state_dict")
        }
        view = self.views[index]
        snapshot = {
            "collector": counters,
            "carrier": self.collector._carrier[self._rows(index)].to_dict(),
            "plant": self._plant_part(self.plants.get_plant_state(), index),
            "global_rng": GlobalRNGState().state_dict(),
            "episode_sum": self.episode_sum[self._rows(index)].clone(),
            "replay_buffer": None if self.agent.on_policy else self.agent.buffer_state(index),
            "stacked_seeds": [seat.seed for seat in self.seats],
        }
        for hook in view.hooks:
            snapshot.update(hook.state_dict())
        return snapshot

    def _restore(self) -> None:
        """Each seed's saved loop state back into the stack (the inverse of :meth:`snapshot`)."""
        saved = [view.state.loop for view in self.views]
        collector = self.collector
        collector.load_state_dict(dict(saved[0]["collector"]), strict=False)
        fresh = collector._carrier
        carriers = [
            TensorDict(s["carrier"], batch_size=[self.per_seed], device=fresh.device) for s in saved
        ]
        carrier = torch.cat(carriers)
        if not set(fresh.keys(True, True)) <= set(carrier.keys(True, True)):
            raise ValueError(
                "the checkpoint's collector carrier does not match this env and policy"
            )
        collector._carrier = carrier
        if not self.agent.on_policy:
            self.agent.load_buffer_states([s["replay_buffer"] for s in saved])
        self.plants.set_plant_state(self._plant_whole([s["plant"] for s in saved]))
        for i, (view, s) in enumerate(zip(self.views, saved, strict=True)):
            self.episode_sum[self._rows(i)].copy_(s["episode_sum"])
            for hook in view.hooks:
                hook.load_state_dict(s)
        GlobalRNGState().load_state_dict(saved[0]["global_rng"])

    def _plant_part(self, state: dict[str, Any], index: int) -> dict[str, Any]:
        """Seed ``index``'s rows of the stack's plant state (the generator's state is the
        stack's, whole)."""
        n = self.plants.batch_size.numel()
        rows = self._rows(index)
        return {
            k: v[rows].clone() if k != "rng" and v.dim() and v.shape[0] == n else v
            for k, v in state.items()
        }

    def _plant_whole(self, parts: Sequence[dict[str, Any]]) -> dict[str, Any]:
        """Inverse of :meth:`_plant_part`: the seeds' rows joined (the generator: the first's)."""
        whole = {}
        for key, value in parts[0].items():
            joined = key != "rng" and value.dim() and value.shape[0] == self.per_seed
            whole[key] = torch.cat([p[key] for p in parts]) if joined else value
        return whole
