"""Tuning the tank's PID on *training* initial states, batched and deterministic.

A fair baseline is tuned as carefully as the agents are trained, and on the same footing: on
initial states drawn with a training seed (``tune_seed``), never on the evaluation seeds (1000
and up). :func:`tune_pid` tunes the anti-windup PID with the derivative on the measurement: a
random search in log-gain space followed by a few rounds of the cross-entropy method (CEM) around
the best candidates; ~2000 gain sets x 32 starts are simulated in one batched simulation of shape
``(candidates, starts)`` with the env's own physics (:meth:`TankLevelEnv.dynamics`), reward and
control law (``PIDPolicy.control``), so what is tuned is exactly what is evaluated.

**Noise-aware, over a distribution of plants.** The tuner simulates the plants the env would
give it (:func:`training_draws`): for the chapter's tank, its training starts; for a tank whose
quantities are drawn per episode (``env=tank_varying``), ``n_starts`` training plants with their
drawn setpoint (and step), outlet coefficient and area; and where the measurement is noisy or the
inflow disturbed, one draw of that noise per plant and step, common to every candidate (common
random numbers), so that the gains are chosen for the noise they will meet. With the default env
none of this is on and the tuner's returns equal the env's.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass

import torch

from rl4eng.plants.env import training_starts
from rl4eng.plants.tank.baselines import CHAPTER_GAINS, PIDPolicy
from rl4eng.plants.tank.env import TankLevelEnv, tank_dynamics
from rl4eng.seeding import derive_seed

__all__ = ["PIDTuning", "TrainingDraws", "pid_returns", "training_draws", "tune_pid", "tuned_pid"]


@dataclass(frozen=True)
class TrainingDraws:
    """The training plants a tuner simulates (``S`` of them), drawn as the env would draw them.

    Attributes:
        starts: initial levels (m), ``(S,)``.
        area: the plants' area (m^2): a float, or ``(S,)`` when drawn.
        outlet_coefficient: likewise.
        setpoints: the setpoint at each step (m), ``(T + 1,)`` (all plants) or ``(S, T + 1)``.
        measurement_noise: added to the true level at each step's measurement (m), ``(T + 1, S)``
            (``None``: exact measurements).
        disturbance: added to the commanded inflow at each step (m^3/s), ``(T, S)`` (``None``).
    """

    starts: torch.Tensor
    area: float | torch.Tensor
    outlet_coefficient: float | torch.Tensor
    setpoints: torch.Tensor
    measurement_noise: torch.Tensor | None = None
    disturbance: torch.Tensor | None = None

    def setpoint_at(self, t: int) -> torch.Tensor:
        """The setpoint of step ``t``: a scalar tensor, or ``(S, 1)``."""
        return self.setpoints[t] if self.setpoints.ndim == 1 else self.setpoints[:, t : t + 1]


def training_draws(env: TankLevelEnv, n: int, seed: int) -> TrainingDraws:
    """``n`` training plants of ``env``'s kind, drawn with ``seed`` (never an evaluation seed).

    The starts (and drawn quantities) are what ``env.with_batch(n, seed=seed).reset()`` draws;
    the noise comes from a stream of its own, derived from ``seed``.
    """
    if not env.varies and not env.stochastic:
        starts = training_starts(env, n, seed, key="level")
        return TrainingDraws(starts, env.area, env.outlet_coefficient, env.setpoint_schedule)
    plants = env.with_batch(n, seed=seed)
    starts = plants.reset().get("level")[..., 0]

    def per_plant(name: str) -> float | torch.Tensor:
        value = plants.plant_value(name)
        return value.clone() if isinstance(value, torch.Tensor) else value

    if plants.varies:
        steps = torch.arange(plants.max_steps + 1, device=plants.device)
        setpoints = torch.stack(
            [plants._drawn_setpoint(torch.full_like(plants.step_count, int(t))) for t in steps],
            dim=-1,
        )
    else:
        setpoints = plants.setpoint_schedule
    gen = torch.Generator(device="cpu").manual_seed(derive_seed(seed, "tune noise") % (2**63))
    horizon = plants.max_steps

    def noise(name: str, length: int) -> torch.Tensor | None:
        std = per_plant(name)
        if not isinstance(std, torch.Tensor) and std == 0:
            return None
        draws = torch.randn(length, n, generator=gen, dtype=starts.dtype)
        return (draws.to(plants.device) * std).to(starts.dtype)

    return TrainingDraws(
        starts,
        per_plant("area"),
        per_plant("outlet_coefficient"),
        setpoints,
        noise("measurement_noise_std", horizon + 1),
        noise("inflow_disturbance_std", horizon),
    )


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
    draws: TrainingDraws | None = None,
) -> torch.Tensor:
    """Episode returns of PID gain sets from given initial levels, in one batched simulation.

    Args:
        env: the tank env (its parameters, setpoint schedule, action mode and horizon are used).
        starts: initial levels (m), shape ``(S,)``.
        kp: proportional gains, shape ``(C,)``; ``ki``, ``kd`` likewise.
        anti_windup: as in :class:`PIDPolicy`.
        derivative_on_measurement: as in :class:`PIDPolicy`.
        draws: the training plants (their ``starts`` replace ``starts``); ``None``: the env's own
            fixed plant from ``starts``, without noise.

    Returns:
        Returns (sum of the env's rewards over ``env.max_steps`` steps), shape ``(C, S)``.
    """
    if draws is None:
        draws = TrainingDraws(starts, env.area, env.outlet_coefficient, env.setpoint_schedule)
    starts = draws.starts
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

    def plants(x: float | torch.Tensor) -> float | torch.Tensor:
        return x.reshape(1, n_start, 1) if isinstance(x, torch.Tensor) else x

    area, outlet = plants(draws.area), plants(draws.outlet_coefficient)
    for t in range(env.max_steps):
        setpoint = draws.setpoint_at(t)
        measured = level
        if draws.measurement_noise is not None:
            noise = draws.measurement_noise[t].reshape(1, n_start, 1)
            measured = (level + noise).clamp(0.0, env.level_max)
        # The env hands the PID the setpoint of step t and scores the step against it too.
        output, integral, previous = policy.control(measured, setpoint, None, integral, previous)
        inflow = (
            env.flow_rates[policy.to_action(output)].unsqueeze(-1) if policy.discrete else output
        )
        actual = inflow
        if draws.disturbance is not None:
            actual = (inflow + draws.disturbance[t].reshape(1, n_start, 1)).clamp(min=0.0)
        new_level = tank_dynamics(
            level,
            actual,
            area=area,
            outlet_coefficient=outlet,
            dt=env.dt,
            level_max=env.level_max,
        )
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
    n_starts: int | None = None,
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
        n_starts: number of training plants (default: 32 starts of a fixed, noise-free tank;
            128 plants of a distribution or with noise, whose returns vary more).
        n_initial: size of the random search.
        n_rounds: CEM rounds.
        population: gain sets per CEM round.
        n_elite: elite set size of the CEM.

    Returns:
        The best gains and how they were found (cached: the same env parameters, seed and search
        are tuned once per process).
    """
    if n_starts is None:
        n_starts = 128 if env.varies or env.stochastic else 32
    key = json.dumps(
        [
            type(env).__name__,
            env.params,
            str(env.device),
            seed,
            n_starts,
            n_initial,
            n_rounds,
            population,
            n_elite,
        ],
        sort_keys=True,
        default=list,
    )
    if key not in _TUNED:
        _TUNED[key] = _tune_pid(env, seed, n_starts, n_initial, n_rounds, population, n_elite)
    return _TUNED[key]


#: the tunings of this process, by env parameters, seed and search (each is deterministic).
_TUNED: dict[str, PIDTuning] = {}


def _tune_pid(
    env: TankLevelEnv,
    seed: int,
    n_starts: int,
    n_initial: int,
    n_rounds: int,
    population: int,
    n_elite: int,
) -> PIDTuning:
    began, began_cpu = time.perf_counter(), time.process_time()
    draws = training_draws(env, n_starts, seed)
    starts = draws.starts
    gen = torch.Generator(device="cpu").manual_seed(int(seed))
    low = torch.tensor([b[0] for b in LOG10_GAIN_BOUNDS], dtype=torch.float64)
    high = torch.tensor([b[1] for b in LOG10_GAIN_BOUNDS], dtype=torch.float64)
    chapter = torch.tensor(CHAPTER_GAINS, dtype=torch.float64).log10().unsqueeze(0)

    def score(log_gains: torch.Tensor) -> torch.Tensor:
        gains = (10.0**log_gains).to(device=env.device, dtype=starts.dtype)
        returns = pid_returns(env, starts, gains[:, 0], gains[:, 1], gains[:, 2], draws=draws)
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
