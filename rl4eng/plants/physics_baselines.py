"""What a :class:`~rl4eng.plants.physics.PhysicsPlant` gets from its declaration alone.

* ``pid``: :class:`rl4eng.control.pid.PID` on the measured state against ``setpoint``, with the
  declared ``pid_gains`` (the engineer's) or, without them, the tuned gains;
* ``pid_tuned``: the same PID with gains chosen by :func:`rl4eng.control.tuning.tune_pid` on
  training draws of the plant (never the evaluation starts);
* ``mpc``: :mod:`rl4eng.control.mpc`'s receding-horizon controller on the plant's StepModel;
* ``random``: uniform actions (seed 0);
* ``optimal``: :func:`rl4eng.control.dp.solve` over a grid of the declared states, checked by
  :func:`rl4eng.control.dp.refine_check` on the standard evaluation starts against ``pid``.

The optimum and its refinement are solved once per plant and parameter set (cached on the
declaration), so a command that asks for the label, the note and the policy solves once.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib.pyplot as plt
import numpy as np
import torch

from rl4eng.plots import check_episode, legend, policy_style, save_figure, steps_alive, to_numpy
from rl4eng.random_policy import RandomPolicy
from rl4eng.seeding import EVAL_SEED, derive_seed

if TYPE_CHECKING:
    from tensordict import TensorDictBase

    from rl4eng.control.dp import Refinement
    from rl4eng.plants.physics import PhysicsEnv, PhysicsPlant
    from rl4eng.policy import FixedPolicy

__all__ = [
    "BEST_SEED",
    "REFINE_EPISODES",
    "episode_returns",
    "physics_baselines",
    "physics_mpc",
    "physics_optimum",
    "physics_refinement",
    "plot_physics_trajectories",
    "reference_pid",
    "standard_starts",
    "time_unit",
]

#: the evaluation starts the refinement check averages over (the standard evaluation set's).
REFINE_EPISODES = 200

#: the seed of the training draws on which a plant without an optimum picks its best baseline.
BEST_SEED = 0
#: the refinement check's reference is ``pid``: without declared gains, the PID tuned with this
#: seed on training draws.
REFERENCE_TUNE_SEED = 0

_REFINEMENTS: dict[tuple, Refinement] = {}
_TUNED: dict[tuple, tuple[float, float, float]] = {}
_BEST: dict[tuple, str] = {}
#: plants whose CEM-planned ``mpc`` has been announced in this process (once each).
_CEM_ANNOUNCED: set[str] = set()
#: the CEM-planned ``mpc`` per plant, parameter set and action format: one object, so that an
#: evaluation that lists it twice (as ``mpc`` and as the best baseline ``optimal``) plans once.
_CEM_MPC: dict[tuple, FixedPolicy] = {}
#: plants whose declared gains were checked against the loop's direction in this process.
_SIGNS_CHECKED: set[tuple] = set()

log = logging.getLogger(__name__)


def _key(plant: PhysicsPlant, env: PhysicsEnv) -> tuple:
    return (type(plant), tuple(sorted((k, repr(v)) for k, v in env.params.items())))


def standard_starts(env: PhysicsEnv, episodes: int = REFINE_EPISODES) -> torch.Tensor:
    """The states the standard evaluation set starts from, ``(episodes, n_state)`` float64.

    The same draw as :func:`rl4eng.evaluate.evaluate` with its default seed makes.
    """
    starts = env.with_batch(episodes, seed=0)
    starts.set_seed(derive_seed(EVAL_SEED, "eval"))
    td = starts.reset()
    return torch.cat([td.get(name).double().cpu() for name in env.state_names], dim=-1)


def make_pid(
    plant: PhysicsPlant, env: PhysicsEnv, gains: tuple[float, float, float]
) -> FixedPolicy:
    """The PID of ``plant`` with ``gains`` ``(kp, ki, kd)``: the measured state to ``setpoint``."""
    from rl4eng.control.pid import PID

    kp, ki, kd = gains
    return PID(
        env,
        measured=plant.measured,
        setpoint="setpoint",
        kp=kp,
        ki=ki,
        kd=kd,
        **plant.pid_options(),
    )


def pid_gains(
    plant: PhysicsPlant, env: PhysicsEnv, *, tune_seed: int
) -> tuple[float, float, float]:
    """The declared ``pid_gains``; without them, the tuned gains (``pid`` is then ``pid_tuned``)."""
    if plant.pid_gains is not None:
        gains = tuple(float(g) for g in plant.pid_gains)
        check_gain_signs(plant, env, gains)
        return gains
    return tuned_gains(plant, env, seed=tune_seed)


def check_gain_signs(plant: PhysicsPlant, env: PhysicsEnv, gains: tuple[float, ...]) -> None:
    """Warn (once per plant and parameter set) where the declared gains act against the loop.

    The PID acts on ``e = setpoint - measured``: a loop where more actuator raises the measured
    state (heating) needs gains >= 0, a reverse-acting one (cooling, :func:`reverse_acting`)
    gains <= 0, read off one step of the model (no warning where the step shows no effect). The
    sign read is the proportional gain's (the integral's where ``kp`` is 0).
    With the wrong sign ``pid`` drives the plant away from its setpoint, and every score (``pid``
    is their 0) and the agents' reward scale (calibrated on ``pid``'s episodes) read off a
    runaway controller.
    """
    lead = next((g for g in gains[:2] if g != 0.0), 0.0)
    key = (*_key(plant, env), gains)
    if lead == 0.0 or key in _SIGNS_CHECKED:
        return
    _SIGNS_CHECKED.add(key)
    direction = loop_direction(plant, env)
    if direction == 0 or (lead < 0.0) == (direction < 0):  # no verdict where one step shows none
        return
    reverse = direction < 0
    actuator = plant.pid_options().get("actuator", 0)
    more = (
        f"more {list(plant.actions)[actuator]} lowers {plant.measured}"
        if reverse
        else f"more {list(plant.actions)[actuator]} raises {plant.measured}"
    )
    flipped = tuple(-g if g else 0.0 for g in gains)
    log.warning(
        "%s.pid_gains=%s act against the loop (%s): pid will run away from the setpoint and "
        "every score is measured from it; give pid_gains=%s, or leave pid_gains out to use the "
        "tuned PID",
        plant.name,
        _gains_text(gains),
        more,
        _gains_text(flipped),
    )


def _gains_text(gains: tuple[float, ...]) -> str:
    return "(" + ", ".join(f"{g:.6g}" for g in gains) + ")"


def reference_pid(
    plant: PhysicsPlant, env: PhysicsEnv, *, tuned_on: PhysicsEnv | None = None
) -> FixedPolicy:
    """``pid`` for ``env``: the declared gains or, without them, tuned on ``tuned_on`` (default
    ``env``) with :data:`REFERENCE_TUNE_SEED`.

    The refinement check's reference and the policy the agents' reward scale is calibrated on.
    """
    gains = pid_gains(
        plant, tuned_on if tuned_on is not None else env, tune_seed=REFERENCE_TUNE_SEED
    )
    return make_pid(plant, env, gains)


def reverse_acting(plant: PhysicsPlant, env: PhysicsEnv) -> bool:
    """True when more actuator lowers the measured state (e.g. cooling), read off the model.

    One step of the model from the middle of the start box, at the driven actuator's low and
    high end (any other actuator at its held value, :meth:`PhysicsPlant.pid_options`).
    """
    return loop_direction(plant, env) < 0


def loop_direction(plant: PhysicsPlant, env: PhysicsEnv) -> int:
    """+1 where more actuator raises the measured state within one step, -1 where it lowers
    it, 0 where the step shows no effect (see :func:`reverse_acting`)."""
    model = plant.step_model(env)
    middle = torch.stack([(model.state_low + model.state_high) / 2] * 2)
    starts = {
        n: torch.tensor(plant.starts.get(n, (0.0, 0.0)), dtype=torch.float64) for n in plant.states
    }
    if plant.starts:
        middle = torch.stack([torch.stack([starts[n].mean() for n in plant.states])] * 2)
    options = plant.pid_options()
    driven = options.get("actuator", 0)
    held = torch.tensor(options["hold"], dtype=torch.float64) if options else model.action_low
    action = torch.stack([held, held])
    action[:, driven] = torch.stack([model.action_low[driven], model.action_high[driven]])
    new, _ = model.step(middle, action, torch.zeros(2, dtype=torch.int64))
    index = plant.state_names.index(plant.measured)
    return int(torch.sign(new[1, index] - new[0, index]))


def tuned_gains(plant: PhysicsPlant, env: PhysicsEnv, *, seed: int) -> tuple[float, float, float]:
    """``(kp, ki, kd)`` chosen by :func:`rl4eng.control.tuning.tune_pid` on training draws."""
    from rl4eng.control.tuning import tune_pid

    key = (*_key(plant, env), "tuned", seed)
    if key not in _TUNED:
        tuning = tune_pid(
            env,
            measured=plant.measured,
            setpoint="setpoint",
            seed=seed,
            reverse=reverse_acting(plant, env),
            **plant.pid_options(),
        )
        _TUNED[key] = tuple(float(tuning.params.get(g, 0.0)) for g in ("kp", "ki", "kd"))
    return _TUNED[key]


def physics_baselines(
    plant: PhysicsPlant, env: PhysicsEnv, *, tune_seed: int, tuned_on: PhysicsEnv | None = None
) -> dict[str, FixedPolicy]:
    """``pid``, ``pid_tuned``, ``mpc`` and ``random`` of a declared plant, for ``env``."""
    tuning_env = tuned_on if tuned_on is not None else env
    policies = {
        "pid": make_pid(plant, env, pid_gains(plant, tuning_env, tune_seed=tune_seed)),
        "pid_tuned": make_pid(plant, env, tuned_gains(plant, tuning_env, seed=tune_seed)),
    }
    policies["mpc"] = physics_mpc(plant, env)
    policies["random"] = RandomPolicy(env, seed=0)
    return policies


def physics_mpc(plant: PhysicsPlant, env: PhysicsEnv) -> FixedPolicy:
    """``mpc`` of a declared plant for ``env``: a DP over its window, or TorchRL's CEM planner.

    A CEM-planned one (more than two states) is built once per plant, parameter set and action
    format and shared: its only state is its seeded random stream, which every evaluation
    restarts (``reset_seed``), and the evaluation harness evaluates an object listed twice once.
    """
    from rl4eng.control.mpc import MPC

    horizon = plant.mpc_horizon or max(1, env.max_steps // 4)
    values = tuple(env.action_values.flatten().tolist()) if env.discrete_actions else None
    key = (*_key(plant, env), env.max_steps, horizon, str(env.device), values)
    if key in _CEM_MPC:  # only CEM-planned ones are kept
        return _CEM_MPC[key]
    mpc = MPC(
        plant.step_model(env),
        env,
        horizon=horizon,
        points=plant.mpc_points or plant.dp_points,
        action_points=plant.dp_action_points,
    )
    if mpc.planner != "cem":
        return mpc
    _CEM_MPC[key] = mpc
    if plant.name not in _CEM_ANNOUNCED:
        _CEM_ANNOUNCED.add(plant.name)
        log.info(
            "mpc of %s: %d states, no DP grid: TorchRL's CEM planner samples %d action sequences "
            "of %d steps in %d rounds at every step of every start; its evaluations take minutes "
            "(the plant's mpc_horizon shortens them)",
            plant.name,
            mpc.model.n_state,
            mpc.cem_options["num_candidates"],
            mpc.horizon,
            mpc.cem_options["optim_steps"],
        )
    return mpc


def physics_refinement(plant: PhysicsPlant, env: PhysicsEnv) -> Refinement:
    """The DP on ``plant.dp_points``, checked by halving its step (cached per parameter set).

    The check's reference is ``pid``'s mean return on the standard evaluation starts (declared
    gains; without them the PID tuned with :data:`REFERENCE_TUNE_SEED`).
    """
    key = _key(plant, env)
    if key not in _REFINEMENTS:
        from rl4eng.control.dp import refine_check

        starts = standard_starts(env)
        probe = env.with_batch(starts.shape[0], seed=0)
        probe.set_seed(derive_seed(EVAL_SEED, "eval"))
        pid = reference_pid(plant, probe, tuned_on=env)
        reference = float(episode_returns(probe, pid).mean())
        _REFINEMENTS[key] = refine_check(
            plant.step_model(env),
            starts,
            reference,
            points=plant.dp_points,
            action_points=plant.dp_action_points,
        )
    return _REFINEMENTS[key]


def physics_optimum(plant: PhysicsPlant, env: PhysicsEnv) -> FixedPolicy:
    """The DP optimum's policy for ``env`` (the grid the refinement check judged).

    A plant with more than two states has no optimum: this is then its best baseline, chosen
    by mean return on training draws (:func:`best_baseline`), never on the evaluation starts.
    """
    if not plant.has_optimum(env):
        best = best_baseline(plant, env)
        return physics_baselines(plant, env, tune_seed=BEST_SEED)[best]
    return physics_refinement(plant, env).solution.policy(env)


def episode_returns(env: PhysicsEnv, policy: FixedPolicy) -> torch.Tensor:
    """Each plant's return over one episode of ``policy`` from a reset of ``env`` (float64).

    TorchRL's ``EnvBase.rollout`` carries the policy's memory keys from step to step; a declared
    plant never terminates early, so every step of the horizon counts.
    """
    td = env.reset()
    trajectory = env.rollout(
        env.max_steps, policy, tensordict=td, auto_reset=False, break_when_any_done=False
    )
    return trajectory["next", "reward"].double().sum(dim=(-2, -1))


def best_baseline(plant: PhysicsPlant, env: PhysicsEnv, *, draws: int = 64) -> str:
    """The baseline (not ``random``) of the best mean return on ``draws`` training starts.

    Tuned with seed :data:`BEST_SEED` and judged on draws of ``derive_seed(BEST_SEED, ...)``: a
    training stream, never the evaluation starts.
    """
    key = (*_key(plant, env), "best")
    if key not in _BEST:
        returns = {}
        probe = env.with_batch(draws, seed=0)
        for name, policy in physics_baselines(plant, probe, tune_seed=BEST_SEED).items():
            if name == "random":
                continue
            probe.set_seed(derive_seed(BEST_SEED, "best baseline draws"))
            if callable(getattr(policy, "reset_seed", None)):
                policy.reset_seed()
            returns[name] = float(episode_returns(probe, policy).mean())
        _BEST[key] = max(returns, key=returns.get)
    return _BEST[key]


# ---------------------------------------------------------------------------------- figure
#: (longest episode in seconds, seconds per unit, unit) of a figure's time axis, shortest first.
_TIME_UNITS = ((600.0, 1.0, "s"), (36_000.0, 60.0, "min"), (172_800.0, 3600.0, "h"))


def time_unit(span: float) -> tuple[float, str]:
    """``(seconds per unit, unit)`` for the time axis of an episode of ``span`` seconds: seconds
    up to 10 minutes, minutes up to 10 hours, hours up to two days, days beyond (a daily
    plant's month reads in days, not in tens of thousands of minutes)."""
    for longest, scale, unit in _TIME_UNITS:
        if span <= longest:
            return scale, unit
    return 86_400.0, "day"


def plot_physics_trajectories(
    plant: PhysicsPlant,
    env: PhysicsEnv,
    trajectories: Mapping[str, TensorDictBase],
    alive: Mapping[str, torch.Tensor],
    path: Path,
    *,
    episode: int = 0,
) -> Path:
    """Every state and actuator of one episode against time, one line per policy.

    The measured state's panel shows the setpoint (pale grey); time is in the unit of
    :func:`time_unit` for the episode's length.
    """
    check_episode(trajectories, episode)
    rows = [*plant.states, *plant.actions]
    fig, axes = plt.subplots(len(rows), 1, figsize=(7.5, 2.2 * len(rows) + 0.6), sharex=True)
    axes = np.atleast_1d(axes)
    span = plant.dt * env.max_steps
    scale, unit = time_unit(span)
    first = next(iter(trajectories.values()))[episode]
    for name, traj in trajectories.items():
        n = steps_alive(alive, name, episode, traj.batch_size[1])
        ep = traj[episode, :n]
        time = np.arange(n + 1) * plant.dt / scale
        style = policy_style(name)
        for ax, state in zip(axes, plant.states, strict=False):
            series = np.concatenate([to_numpy(ep[state][:1, 0]), to_numpy(ep["next", state][:, 0])])
            ax.plot(time, series, label=name, linewidth=1.4, **style)
        values = _actuator_values(env, ep["action"])
        for i, ax in enumerate(axes[len(plant.states) :]):
            ax.step(time[:-1], values[:, i], where="post", linewidth=1.2, label=name, **style)
    measured = list(plant.states).index(plant.measured)
    setpoint = to_numpy(first["setpoint"][:, 0])
    full_time = np.arange(len(setpoint) + 1) * plant.dt / scale
    axes[measured].step(
        full_time,
        np.append(setpoint, setpoint[-1]),
        where="post",
        color="#d0d0d0",
        linewidth=4.0,
        label="setpoint",
        zorder=1,
    )
    for ax, row in zip(axes, rows, strict=True):
        unit_of = plant.units.get(row, "")
        ax.set_ylabel(f"{row} ({unit_of})" if unit_of else row, fontsize=9)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel(f"time ({unit})")
    legend(axes[0], loc="best")
    start = ", ".join(f"{s} {float(first[s][0, 0]):.3g}" for s in plant.states)
    axes[0].set_title(f"{plant.title}: every policy from the same start ({start})", fontsize=10)
    return save_figure(fig, path)


def _actuator_values(env: PhysicsEnv, action: torch.Tensor) -> np.ndarray:
    """``(T, n_actions)`` physical values of an episode's actions."""
    if env.discrete_actions:
        return to_numpy(env.action_values.cpu()[action.reshape(-1).cpu()])
    low, high = env.action_low.cpu(), env.action_high.cpu()
    return to_numpy(action.reshape(action.shape[0], -1).cpu().clamp(low, high))
