"""Choosing a baseline's parameters on training draws of the plant, by differential evolution.

A fair baseline is tuned as carefully as the agents are trained, and on the same footing: on
plants the env itself draws with a *training* seed, never on the evaluation starts. :func:`tune`
maximises the mean episode return of a policy over a box of its parameters:

* **Training draws.** ``n_starts`` plants come from ``env.with_batch(n_starts,
  seed=derive_seed(seed, "tune draws"))`` (starts, and any quantity the env draws per episode).
  Every candidate is simulated from the *same* draws (their plant state tiled with
  :meth:`~rl4eng.plants.env.EngineeringEnv.get_plant_state` / ``set_plant_state``), so candidates
  are compared on common starts; noise the env draws per step is drawn afresh for each.
* **One batched rollout per generation.** ``C`` candidates x ``S`` draws run as one env of
  ``C * S`` plants through the env's own ``step`` and reward, the policy built once with
  per-plant parameter tensors (:class:`~rl4eng.control.pid.PID` takes per-plant gains), so what
  is tuned is exactly what is evaluated.
* **The search: SciPy's differential evolution** (``scipy.optimize.differential_evolution``,
  ``vectorized=True``, ``polish=False``). Why: it is derivative-free and global (a PID's return
  is a rugged function of its gains, with flat saturated regions and a cliff at instability), it
  needs no starting point, its population maps onto one batched rollout per generation, and it is
  deterministic given its generator. Parameters with a ``"log"`` scale are searched in log10.
* **Budget.** ``budget`` parameter sets in all (default 2000): a population of
  ``popsize * n_params`` (default 15 per parameter) over ``budget // population - 1``
  generations; the search runs its generations to the end (``tol=0``), so the budget is what
  is spent. With the defaults on the chapter tank (32 draws, 100 steps): 1980 x 32 episodes in
  44 generations, 8 s of CPU on one thread (most of it TorchRL's per-step env overhead: 44 x 100
  steps), to a training return of -6.8976 against -6.8977 for the tank's own tuner
  (:mod:`rl4eng.plants.tank.tuning`, 2049 gain sets, 0.4 s: it steps its physics directly).
  The default is not more than the test plants need: with the same seed, a search of 1000 /
  1500 / 2000 gain sets reaches a training return of -322.539 / -322.496 / -322.496 on the
  heated room of ``tests/plants``, -1.42780 / -1.42674 / -1.42666 on the two tanks and
  -2551.2 / -2451.4 / -2395.1 on the CSTR (still improving): a smaller budget tunes a worse PID
  on two of the three. At 2000 the search takes 1.4 to 2.0 s of one core per plant there.
* **Deterministic.** The draws and the search's generator both come from ``seed``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping
from typing import Literal

import numpy as np
import torch
from torchrl.data import Bounded
from torchrl.envs.utils import step_mdp

from rl4eng.control.pid import PID, Measured
from rl4eng.errors import ConfigError
from rl4eng.policy import FixedPolicy
from rl4eng.seeding import derive_seed

__all__ = ["Tuning", "pid_space", "simulate_returns", "tune", "tune_pid"]

#: a parameter's search range: ``(low, high)`` (linear) or ``(low, high, "log" | "linear")``.
Range = tuple[float, float] | tuple[float, float, Literal["log", "linear"]]
#: builds the policy of parameter sets ``(N, P)``, one row per plant of ``env``.
MakePolicy = Callable[..., FixedPolicy]
#: at most this many plants are simulated at once (candidates x draws).
_MAX_PLANTS = 8192


@dataclasses.dataclass(frozen=True)
class Tuning:
    """Result of :func:`tune` (and :func:`tune_pid`).

    Attributes:
        params: the best parameters found, by name.
        train_return: their mean episode return on the training draws.
        evaluations: parameter sets simulated.
        n_starts: training draws each was simulated on.
        seed: the seed of the draws and of the search.
        seconds: wall time of the search (s).
        method: the search (``"scipy differential_evolution"``).
    """

    params: dict[str, float]
    train_return: float
    evaluations: int
    n_starts: int
    seed: int
    seconds: float = dataclasses.field(compare=False)
    method: str = "scipy differential_evolution"

    def __getattr__(self, name: str) -> float:
        # tuning.kp as well as tuning.params["kp"].
        params = self.__dict__.get("params", {})
        if name in params:
            return params[name]
        raise AttributeError(name)


def _ranges(space: Mapping[str, Range]) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    names, lows, highs, logs = [], [], [], []
    for name, entry in space.items():
        scale = entry[2] if len(entry) == 3 else "linear"
        low, high = float(entry[0]), float(entry[1])
        if scale not in ("log", "linear") or not low < high or (scale == "log" and low <= 0):
            raise ConfigError(
                f"tuning range {name}={tuple(entry)!r} is invalid: give (low, high) with low < "
                "high, and low > 0 for a 'log' scale"
            )
        names.append(name)
        logs.append(scale == "log")
        lows.append(math.log10(low) if scale == "log" else low)
        highs.append(math.log10(high) if scale == "log" else high)
    if not names:
        raise ConfigError("the tuning space is empty: name at least one parameter to tune")
    return names, np.array(lows), np.array(highs), np.array(logs)


def simulate_returns(
    env,
    make_policy: MakePolicy,
    params: torch.Tensor,
    *,
    n_starts: int,
    draw_seed: int,
) -> torch.Tensor:
    """Mean episode return (float64 ``(C,)``) of parameter sets ``(C, P)`` on training draws.

    Args:
        env: the plant's env (any batch size: its parameters are reused).
        make_policy: ``make_policy(env, params)`` with ``params`` of shape ``(N, P)`` (one row per
            plant of that env) returns the policy.
        params: the candidates, in physical units.
        n_starts: training draws per candidate.
        draw_seed: the seed of the draws (``env.with_batch(n_starts, seed=draw_seed)``).
    """
    draws = env.with_batch(n_starts, seed=draw_seed)
    draws.reset()
    state = draws.get_plant_state()
    per_chunk = max(1, _MAX_PLANTS // n_starts)
    out = []
    for first in range(0, params.shape[0], per_chunk):
        chunk = params[first : first + per_chunk]
        count = chunk.shape[0]
        plants = env.with_batch(count * n_starts, seed=derive_seed(draw_seed, "tune noise"))
        plants.reset()
        tiled = {
            name: value.repeat(count, *([1] * (value.ndim - 1)))
            for name, value in state.items()
            if name != "rng"
        }
        tiled["rng"] = plants.rng.get_state()
        plants.set_plant_state(tiled)
        policy = make_policy(plants, chunk.repeat_interleave(n_starts, dim=0))
        out.append(_episode_returns(plants, policy).reshape(count, n_starts).mean(-1))
    return torch.cat(out)


@torch.no_grad()
def _episode_returns(plants, policy) -> torch.Tensor:
    """Return of each plant's episode from its present state (float64, flat)."""
    td = plants.place()
    total = torch.zeros(plants.batch_size, dtype=torch.float64, device=plants.device)
    alive = torch.ones(plants.batch_size, dtype=torch.bool, device=plants.device)
    for _ in range(int(plants.max_steps)):
        td = plants.step(policy(td))
        reward = td.get(("next", "reward")).reshape(plants.batch_size).to(torch.float64)
        total += torch.where(alive, reward, 0.0)
        alive &= ~td.get(("next", "done")).reshape(plants.batch_size)
        td = step_mdp(td, keep_other=True)
    return total.reshape(-1)


class _SimulationError(RuntimeError):
    """A candidate's simulation failed (carried past scipy, which rewrites a ``TypeError`` or
    ``ValueError`` of the objective into a message about its map)."""

    def __init__(self, error: Exception) -> None:
        super().__init__(str(error))
        self.error = error


def tune(
    make_policy: MakePolicy,
    space: Mapping[str, Range],
    env,
    *,
    budget: int = 2000,
    seed: int = 12345,
    n_starts: int = 32,
    popsize: int = 15,
    x0: Mapping[str, float] | None = None,
    draw_seed: int | None = None,
) -> Tuning:
    """Maximise a policy's mean training return over a box of its parameters.

    Args:
        make_policy: ``make_policy(env, params)``: the policy for an env of ``N`` plants, with
            ``params`` a float64 ``(N, P)`` tensor, column ``i`` the ``i``-th name of ``space``.
        space: name -> ``(low, high)`` or ``(low, high, "log")`` (searched in log10).
        env: the plant's env (its parameters; the draws come from ``with_batch``).
        budget: parameter sets simulated in all (>= 2 generations of the population).
        seed: seed of the search and (through ``derive_seed``) of the training draws.
        n_starts: training draws each candidate is simulated on.
        popsize: population per parameter (DE's ``popsize``).
        x0: a starting candidate put in the first population (e.g. hand-tuned gains).
        draw_seed: the draws' seed instead of ``derive_seed(seed, "tune draws")``.

    Returns:
        The best parameters and how they were found.

    Raises:
        ConfigError: an empty or invalid space, or a budget below two generations.
    """
    # Imported here: scipy.optimize takes longer to import than the rest of rl4eng.control, and
    # every plant imports the PID through this package.
    from scipy.optimize import differential_evolution

    names, lows, highs, logs = _ranges(space)
    generations = _generations(budget, popsize * len(names), n_starts)
    draw_seed = derive_seed(seed, "tune draws") if draw_seed is None else int(draw_seed)
    began = time.perf_counter()
    spent = 0

    def physical(x: np.ndarray) -> torch.Tensor:
        values = np.where(logs[:, None], 10.0**x, x)  # x: (P, M)
        return torch.as_tensor(values.T.copy(), dtype=torch.float64)

    def cost(x: np.ndarray) -> np.ndarray:
        nonlocal spent
        x = np.asarray(x).reshape(len(names), -1)
        spent += x.shape[1]
        try:
            returns = simulate_returns(
                env, make_policy, physical(x), n_starts=n_starts, draw_seed=draw_seed
            )
        except (TypeError, ValueError) as error:  # scipy would hide it behind its own message
            raise _SimulationError(error) from error
        # A diverging candidate (NaN) is the worst, not a crash of the search.
        return np.nan_to_num(-returns.numpy(), nan=np.inf)

    start = None if x0 is None else _start_point(x0, names, logs, lows, highs)
    try:
        result = differential_evolution(
            cost,
            bounds=list(zip(lows, highs, strict=True)),
            popsize=popsize,
            maxiter=generations,
            tol=0.0,
            polish=False,
            vectorized=True,
            updating="deferred",
            init="latinhypercube",
            x0=start,
            rng=np.random.default_rng(int(seed) % (2**63)),
        )
    except _SimulationError as failed:  # the plant's or the policy's own error, as raised
        raise failed.error.with_traceback(failed.error.__traceback__) from None
    best = physical(np.asarray(result.x).reshape(-1, 1))[0].tolist()
    return Tuning(
        params=dict(zip(names, best, strict=True)),
        train_return=float(-result.fun),
        evaluations=spent,
        n_starts=int(n_starts),
        seed=int(seed),
        seconds=time.perf_counter() - began,
    )


def _generations(budget: int, population: int, n_starts: int) -> int:
    """The generations after the first that ``budget`` candidates pay for (at least one)."""
    generations = int(budget) // population - 1
    if generations < 1 or n_starts < 1:
        raise ConfigError(
            f"tuning budget={budget} is too small: it must cover two generations of "
            f"{population} candidates (budget >= {2 * population}), with n_starts >= 1"
        )
    return generations


def _start_point(x0, names, logs, lows, highs) -> np.ndarray:
    """``x0`` in the search's coordinates (log10 where searched so), inside the box."""
    start = np.array(
        [math.log10(x0[n]) if log else float(x0[n]) for n, log in zip(names, logs, strict=True)]
    )
    return np.clip(start, lows, highs)


def pid_space(span: float, dt: float, *, decades: float = 3.0) -> dict[str, Range]:
    """A log-scale box of PID gains around the plant's natural scale.

    ``k0 = span``, the actuator range per unit of measurement error over the measured range, is
    the gain that drives the actuator across its range for an error across the measured range;
    the box is ``Kp in k0 [1e-3, 1e3]``, ``Ki in k0 / dt [1e-5, 1e2]``, ``Kd in k0 dt [1e-4,
    1e2]`` (``decades`` = 3 sets the widths shown), wide enough for slow and fast loops.

    Args:
        span: actuator range / measured range (actuator unit per measurement unit, > 0).
        dt: control period (s).
        decades: half-width of the Kp box in decades (the others scale with it).
    """
    k0, d = float(span), float(decades)
    return {
        "kp": (k0 * 10**-d, k0 * 10**d, "log"),
        "ki": (k0 / dt * 10 ** (-5 * d / 3), k0 / dt * 10 ** (2 * d / 3), "log"),
        "kd": (k0 * dt * 10 ** (-4 * d / 3), k0 * dt * 10 ** (2 * d / 3), "log"),
    }


def _measured_span(env, measured: Measured, n: int, seed: int) -> float:
    """The measured entry's range: its spec bounds where finite, else its spread over draws."""
    key, index = (measured, None) if isinstance(measured, str) else measured
    spec = env.observation_spec.get(key, None)
    # An Unbounded spec's box holds the dtype's extremes: only a Bounded one says the range.
    if isinstance(spec, Bounded):
        low = spec.space.low.reshape(-1, spec.shape[-1])[0, index or 0]
        high = spec.space.high.reshape(-1, spec.shape[-1])[0, index or 0]
        if math.isfinite(float(low)) and math.isfinite(float(high)) and high > low:
            return float(high - low)
    td = env.with_batch(n, seed=seed).reset()
    values = td.get(key)
    values = values[..., index] if index is not None else values
    spread = float(values.max() - values.min())
    return spread if spread > 0 else 1.0


def tune_pid(
    env,
    *,
    measured: Measured,
    setpoint: str | float = "setpoint",
    space: Mapping[str, Range] | None = None,
    budget: int = 2000,
    seed: int = 12345,
    n_starts: int = 32,
    reverse: bool = False,
    x0: Mapping[str, float] | None = None,
    draw_seed: int | None = None,
    **pid_options,
) -> Tuning:
    """Tune a :class:`~rl4eng.control.pid.PID`'s gains ``kp``, ``ki``, ``kd`` on training draws.

    Args:
        env: the plant's env.
        measured: the measured entry (as :class:`~rl4eng.control.pid.PID` takes it).
        setpoint: the setpoint key or value.
        space: the gains' search box (default :func:`pid_space` from the actuator's range over
            the measured range: the measured key's spec bounds where finite, else the spread of
            its values at the training starts); names from ``kp``, ``ki``, ``kd`` (a name left
            out keeps the PID's default, 0).
        budget: gain sets simulated (see the module docstring).
        seed: seed of the draws and of the search.
        n_starts: training draws per gain set.
        reverse: a reverse-acting loop (more actuator lowers the measurement, e.g. cooling):
            the gains are searched negative.
        x0: a starting gain set (positive magnitudes; ``reverse`` flips them).
        draw_seed: the draws' seed instead of ``derive_seed(seed, "tune draws")``.
        **pid_options: further :class:`~rl4eng.control.pid.PID` options (``anti_windup``,
            ``derivative``, ``derivative_filter_time``, ``memory_prefix``, ...).

    Returns:
        The :class:`Tuning`; ``tuning.kp`` etc. are the signed gains.
    """
    sign = -1.0 if reverse else 1.0
    if space is None:
        probe_seed = derive_seed(seed, "tune draws") if draw_seed is None else int(draw_seed)
        measured_span = _measured_span(env, measured, n_starts, probe_seed)
        probe = PID(env, measured=measured, setpoint=setpoint, kp=1.0, **pid_options)
        span = max(probe.high - probe.low, 1e-12) / measured_span
        space = pid_space(span, probe.dt)
    unknown = set(space) - {"kp", "ki", "kd"}
    if unknown:
        raise ConfigError(
            f"tune_pid tunes kp, ki and kd; the space names {sorted(unknown)}: use tune() for "
            "other parameters"
        )
    names = list(space)

    def make_policy(plants, params: torch.Tensor) -> PID:
        gains = {name: sign * params[:, i].to(torch.float32) for i, name in enumerate(names)}
        return PID(plants, measured=measured, setpoint=setpoint, **gains, **pid_options)

    result = tune(
        make_policy,
        space,
        env,
        budget=budget,
        seed=seed,
        n_starts=n_starts,
        x0=x0,
        draw_seed=draw_seed,
    )
    signed = {name: sign * value for name, value in result.params.items()}
    return dataclasses.replace(result, params=signed)
