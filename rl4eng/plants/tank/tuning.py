"""Tuning the tank's PID on *training* initial states, batched and deterministic.

A fair baseline is tuned as carefully as the agents are trained, and on the same footing: on
initial states drawn with a training seed (``tune_seed``), never on the evaluation seeds (1000
and up). :func:`tune_pid` tunes the anti-windup PID with the derivative on the measurement: a
random search in log-gain space followed by a few rounds of the cross-entropy method (CEM) around
the best candidates; ~2000 gain sets x 32 starts are simulated in one batched simulation of shape
``(candidates, starts)`` with the env's own physics (:meth:`TankLevelEnv.dynamics`), reward and
control law (``PIDPolicy.control``), so what is tuned is exactly what is evaluated.

The simulation is noise-free: the tank's optional measurement noise and inflow disturbance are
not modelled by the tuner (it tunes on the nominal plant); with the default env they are off and
the tuner's returns equal the env's.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch

from rl4eng.plants.env import training_starts
from rl4eng.plants.tank.baselines import CHAPTER_GAINS, PIDPolicy
from rl4eng.plants.tank.env import TankLevelEnv

__all__ = ["PIDTuning", "pid_returns", "tune_pid", "tuned_pid"]

#: log10 search box of the tuned PID's gains ``(Kp, Ki, Kd)``.
LOG10_GAIN_BOUNDS = ((-2.0, 1.5), (-3.0, 1.0), (-3.0, 1.0))


# ---------------------------------------------------------------------------------------- PID
def pid_returns(
    env: TankLevelEnv,
    starts: torch.Tensor,
    kp: torch.Tensor,
    ki: torch.Tensor,
    kd: torch.Tensor,
    *,
    anti_windup: bool = True,
    derivative_on_measurement: bool = True,
) -> torch.Tensor:
    """Episode returns of PID gain sets from given initial levels, in one batched simulation.

    Args:
        env: the tank env (its parameters, setpoint schedule, action mode and horizon are used).
        starts: initial levels (m), shape ``(S,)``.
        kp: proportional gains, shape ``(C,)``; ``ki``, ``kd`` likewise.
        anti_windup: as in :class:`PIDPolicy`.
        derivative_on_measurement: as in :class:`PIDPolicy`.

    Returns:
        Returns (sum of the env's rewards over ``env.max_steps`` steps), shape ``(C, S)``.
    """
    n_cand, n_start = kp.shape[0], starts.shape[0]
    policy = PIDPolicy(
        env,
        kp=kp.reshape(n_cand, 1),
        ki=ki.reshape(n_cand, 1),
        kd=kd.reshape(n_cand, 1),
        anti_windup=anti_windup,
        derivative_on_measurement=derivative_on_measurement,
    )
    level = starts.reshape(1, n_start, 1).expand(n_cand, n_start, 1).clone()
    total = torch.zeros(n_cand, n_start, 1, dtype=torch.float64, device=level.device)
    integral = previous = None
    for t in range(env.max_steps):
        setpoint = env.setpoint_schedule[t]
        # The env hands the PID the setpoint of step t and scores the step against it too.
        output, integral, previous = policy.control(level, setpoint, None, integral, previous)
        inflow = (
            env.flow_rates[policy.to_action(output)].unsqueeze(-1) if policy.discrete else output
        )
        new_level = env.dynamics(level, inflow)
        total += env.reward_of(new_level, inflow, setpoint)
        level = new_level
    return total[..., 0]


@dataclass(frozen=True)
class PIDTuning:
    """Result of :func:`tune_pid`.

    Attributes:
        kp, ki, kd: the best gains found.
        train_return: their mean episode return on the training starts.
        chapter_train_return: the chapter's gains (with the tuned PID's structure) there.
        n_candidates: number of gain sets simulated.
        n_starts: number of training starts.
        seed: the ``tune_seed`` of the training starts and of the search.
        seconds: wall time of the search (s).
        cpu_seconds: CPU time of this process during the search (s; steadier than the wall
            time on a shared machine).
    """

    kp: float
    ki: float
    kd: float
    train_return: float
    chapter_train_return: float
    n_candidates: int
    n_starts: int
    seed: int
    seconds: float
    cpu_seconds: float


def tune_pid(
    env: TankLevelEnv,
    *,
    seed: int = 12345,
    n_starts: int = 32,
    n_initial: int = 512,
    n_rounds: int = 6,
    population: int = 256,
    n_elite: int = 32,
) -> PIDTuning:
    """Maximise the mean episode return of the anti-windup PID over its gains.

    Random search over :data:`LOG10_GAIN_BOUNDS` (plus the chapter's gains), then ``n_rounds``
    of CEM: sample ``population`` gain sets from a Gaussian (in log10 space) fitted to the
    ``n_elite`` best sets found so far. Deterministic given ``seed``.

    Args:
        env: the tank env to tune for (continuous or discrete actions).
        seed: seed of the training starts and of the search's generator.
        n_starts: number of training initial levels.
        n_initial: size of the random search.
        n_rounds: CEM rounds.
        population: gain sets per CEM round.
        n_elite: elite set size of the CEM.

    Returns:
        The best gains and how they were found.
    """
    began, began_cpu = time.perf_counter(), time.process_time()
    starts = training_starts(env, n_starts, seed, key="level")
    gen = torch.Generator(device="cpu").manual_seed(int(seed))
    low = torch.tensor([b[0] for b in LOG10_GAIN_BOUNDS], dtype=torch.float64)
    high = torch.tensor([b[1] for b in LOG10_GAIN_BOUNDS], dtype=torch.float64)
    chapter = torch.tensor(CHAPTER_GAINS, dtype=torch.float64).log10().unsqueeze(0)

    def score(log_gains: torch.Tensor) -> torch.Tensor:
        gains = (10.0**log_gains).to(device=env.device, dtype=starts.dtype)
        returns = pid_returns(env, starts, gains[:, 0], gains[:, 1], gains[:, 2])
        return returns.mean(-1).cpu()

    first = low + (high - low) * torch.rand(n_initial, 3, generator=gen, dtype=torch.float64)
    tried = torch.cat([chapter, first])
    scores = score(tried)
    chapter_return = float(scores[0])
    for _ in range(n_rounds):
        elite = tried[scores.topk(min(n_elite, len(scores))).indices]
        # A floor on the spread keeps the search from collapsing onto a float-noise ridge.
        mean, std = elite.mean(0), elite.std(0).clamp(min=0.02)
        noise = torch.randn(population, 3, generator=gen, dtype=torch.float64)
        fresh = torch.maximum(torch.minimum(mean + std * noise, high), low)
        tried = torch.cat([tried, fresh])
        scores = torch.cat([scores, score(fresh)])
    best = int(scores.argmax())
    kp, ki, kd = (10.0 ** tried[best]).tolist()
    return PIDTuning(
        kp=kp,
        ki=ki,
        kd=kd,
        train_return=float(scores[best]),
        chapter_train_return=chapter_return,
        n_candidates=len(tried),
        n_starts=n_starts,
        seed=int(seed),
        seconds=time.perf_counter() - began,
        cpu_seconds=time.process_time() - began_cpu,
    )


def tuned_pid(
    env: TankLevelEnv,
    *,
    tune_seed: int = 12345,
    tuned_on: TankLevelEnv | None = None,
    **search,
) -> PIDPolicy:
    """The anti-windup, derivative-on-measurement PID with gains from :func:`tune_pid`.

    Args:
        env: the tank env the policy runs on.
        tune_seed: seed of the training starts and of the search.
        tuned_on: tune on this tank instead of ``env`` (same action space): the training plant,
            for a PID frozen as it was tuned while ``env`` changed.
        **search: further keyword arguments of :func:`tune_pid`.

    Returns:
        A :class:`PIDPolicy` whose ``kp``, ``ki``, ``kd`` are the tuned gains (floats) and whose
        ``tuning`` attribute holds the :class:`PIDTuning` record.
    """
    result = tune_pid(env if tuned_on is None else tuned_on, seed=tune_seed, **search)
    policy = PIDPolicy(
        env,
        kp=result.kp,
        ki=result.ki,
        kd=result.kd,
        anti_windup=True,
        derivative_on_measurement=True,
    )
    policy.tuning = result
    return policy
