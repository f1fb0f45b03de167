"""What lets the default agents learn on a plant they never saw: inputs and rewards of order one.

A network learns fastest when its inputs are of order one and a critic when the values it must
fit are; a plant's physical units give neither (a room at 20 °C, a cost of 1e4 per episode).
Rather than a scale typed per observation entry for each plant, the agents calibrate both from
the plant itself, once, before training:

* **the observation** is standardised by TorchRL's ``ObservationNorm``: from the observation
  spec's bounds where the plant declares finite ones (``Bounded``: mapped onto ``[-1, 1]``), else
  from the per-feature mean and standard deviation of one episode of ``plants`` training plants
  under uniformly random actions (a feature that does not vary, such as a fixed setpoint, is
  centred and left at unit scale, so a changed plant still shows the change);
* **the reward** the critic and the value targets see is multiplied (TorchRL's ``RewardScaling``)
  by ``1 / rms(G)``, the root mean square of the discounted return-to-go of every step of one
  episode from the same starts, run by the plant's own controller where it names one
  (:meth:`~rl4eng.plants.plant.Plant.calibration_policy`: a declared plant's ``pid``), else by the
  random actions, so that the values a critic fits are of order one where a controller works
  (the controller's factor at most ``controller_cap`` times random actions': PPO's
  :data:`CONTROLLER_FACTOR_CAP`, DQN's :data:`DQN_CONTROLLER_CAP`). Random actions alone can be
  far costlier than any controller (a room whose open fan chills it: -3841 per episode against
  the PID's -167), which made the scale 35 times too small there for PPO's critic to tell good
  policies apart. DQN's replay buffer holds both kinds of return (its exploration anneals from
  random actions to its greedy policy), and a factor fitted to the controller's alone failed it
  where random actions cost far more: on a water tower whose low level costs 100 per m squared
  (random actions' factor 40 times smaller than the PID's; ``tests/plants/water_tower.py``),
  DQN's cap of 6 raised its mean score over eight seeds from 0.33 to 0.44, and on the ventilated
  room (35 times) from 0.82 to 0.85; a plant whose ratio is below the cap is unchanged (the
  geometric mean of both factors, tried on every plant, lowered the heated room's, at 3.8
  times, from 0.88 to 0.83 over fourteen seeds). The returns the run reports are
  the plant's own: only the learning signal is scaled. With normalised advantages the scale
  changes the critic's targets alone (PPO); for DQN it scales the Q values, which leaves the
  greedy action unchanged.

The calibration runs on copies of the training env (:meth:`EngineeringEnv.with_batch`, its own
seed) with the project's :class:`~rl4eng.random_policy.RandomPolicy` (its own generator) and
the plant's controller: the training env and the global random state are untouched, the same
plant always gives the same statistics, and the statistics are buffers of the agent's modules,
so they are checkpointed.

The action side: :class:`InActionUnits` reads a Gaussian policy's network output in half-ranges
of the action around its centre, so a zero output acts mid-range with a spread of half the range
in any units.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn
from torchrl.data import Bounded
from torchrl.envs import ObservationNorm, RewardScaling
from torchrl.envs.utils import step_mdp

from rl4eng.plants.env import EngineeringEnv
from rl4eng.plants.registry import PLANTS
from rl4eng.random_policy import RandomPolicy

__all__ = [
    "CONTROLLER_FACTOR_CAP",
    "DQN_CONTROLLER_CAP",
    "Calibration",
    "InActionUnits",
    "NormalisedObservation",
    "calibrate",
    "episodes_end_terminal",
    "plant_scales",
    "reward_scaling",
]

#: a standard deviation below this fraction of a feature's magnitude (+1) counts as constant.
_CONSTANT = 1e-6
#: the most times a controller's calibration may raise the reward factor over random actions'
#: (35 on the ventilated test room): a controller whose returns are about zero, such as one that
#: starts at its setpoint on a plant already at rest there, would otherwise make it unbounded.
CONTROLLER_FACTOR_CAP = 100.0
#: DQN's cap (:attr:`~rl4eng.agents.dqn.DQNConfig.controller_cap`): its replay holds the returns
#: of its exploration, from random actions on (the module docstring has the measurements).
DQN_CONTROLLER_CAP = 6.0


@dataclasses.dataclass(frozen=True)
class Calibration:
    """What one calibration of a plant found.

    Attributes:
        loc: per-feature centre of the observation, ``(n_obs,)``.
        scale: per-feature scale (``(x - loc) / scale`` is of order one), ``(n_obs,)``.
        reward_scale: the factor on the rewards the learning sees (``1 / rms`` of the discounted
            return-to-go of the calibration episodes).
        source: where the observation's statistics came from: ``"bounds"`` (the observation
            spec's) or ``"random actions"``.
        reward_source: whose returns set ``reward_scale``: ``"controller"`` (the plant's
            :meth:`~rl4eng.plants.plant.Plant.calibration_policy`) or ``"random actions"``.
    """

    loc: torch.Tensor
    scale: torch.Tensor
    reward_scale: float
    source: str
    reward_source: str = "random actions"


def _finite_bounds(env: EngineeringEnv) -> tuple[torch.Tensor, torch.Tensor] | None:
    spec = env.observation_spec["observation"]
    if not isinstance(spec, Bounded):
        return None
    n_obs = spec.shape[-1]
    low = spec.space.low.reshape(-1, n_obs)[0].float()
    high = spec.space.high.reshape(-1, n_obs)[0].float()
    if not (torch.isfinite(low).all() and torch.isfinite(high).all() and (high > low).all()):
        return None
    return low, high


def _episode(env: EngineeringEnv, policy) -> tuple[list, list, list]:
    """One episode of every plant of ``env`` from a reset: ``(observations, rewards, alive)``.

    Per step: the observations of the plants still in their first episode, every plant's reward
    (float64) and the mask of the plants still in their first episode.
    """
    td = env.reset()
    seen, rewards, alive = [], [], []
    running = torch.ones(env.batch_size, dtype=torch.bool, device=env.device)
    for _ in range(env.max_steps):
        seen.append(td["observation"][running])
        td = env.step(policy(td))
        rewards.append(td["next", "reward"].reshape(env.batch_size).double())
        alive.append(running.clone())
        running = running & ~td["next", "done"].reshape(env.batch_size)
        td = step_mdp(td)
        if not running.any():
            break
    return seen, rewards, alive


def _rms_to_go(rewards: list, alive: list, gamma: float) -> float:
    """The root mean square of the discounted return-to-go of every step of :func:`_episode`."""
    to_go, returns = torch.zeros_like(rewards[0]), []
    for reward, live in zip(reversed(rewards), reversed(alive), strict=True):
        to_go = torch.where(live, reward + gamma * to_go, torch.zeros_like(to_go))
        returns.append(to_go[live])
    return float(torch.cat(returns).pow(2).mean().sqrt())


@torch.no_grad()
def calibrate(
    env: EngineeringEnv,
    *,
    gamma: float,
    plants: int = 256,
    seed: int = 0,
    controller_cap: float = CONTROLLER_FACTOR_CAP,
) -> Calibration:
    """Calibrate the observation and reward scales of ``env`` (see the module docstring).

    Args:
        env: the training env (any batch size; a copy of ``plants`` plants is simulated).
        gamma: the discount of the return-to-go whose size sets the reward scale.
        plants: plants of the calibration episode.
        seed: seed of the copy and of the random policy.
        controller_cap: the most times the controller's reward factor may be random actions'.
    """
    calibration = env.with_batch(plants, seed=seed)
    seen, rewards, alive = _episode(calibration, RandomPolicy(calibration, seed=seed))
    rms, reward_source = _rms_to_go(rewards, alive, gamma), "random actions"
    plant = PLANTS.get(env.name)
    if plant is not None:
        controlled = env.with_batch(plants, seed=seed)  # the same starts and noise
        controller = plant.calibration_policy(controlled)
        if controller is not None:
            _, rewards, alive = _episode(controlled, controller)
            rms = max(_rms_to_go(rewards, alive, gamma), rms / controller_cap)
            reward_source = "controller"
    reward_scale = 1.0 / rms if rms > 1e-12 else 1.0
    observations = torch.cat(seen).reshape(-1, seen[0].shape[-1]).double()
    bounds = _finite_bounds(env)
    if bounds is not None:
        low, high = bounds
        loc, scale, source = (high + low) / 2, (high - low) / 2, "bounds"
    else:
        loc, std = observations.mean(0), observations.std(0)
        constant = std <= _CONSTANT * (loc.abs() + 1.0)
        scale = torch.where(constant, torch.ones_like(std), std).float()
        loc, source = loc.float(), "random actions"
    return Calibration(
        loc.to(env.device), scale.to(env.device), reward_scale, source, reward_source
    )


@torch.no_grad()
def episodes_end_terminal(
    env: EngineeringEnv, *, within: int | None = None, plants: int = 64, seed: int = 0
) -> bool:
    """True when every episode of ``env`` ends in a terminal state within ``within`` steps.

    One episode of ``plants`` copies of the plant under uniformly random actions (a copy with
    its own seed, as :func:`calibrate`'s): each must end ``terminated`` within ``within`` steps
    (``None``: ``env.max_steps``). Such a plant's objective is the sum of the rewards up to its
    end (a daily cost); an episode cut at ``max_steps`` (``truncated``: the plant would go on),
    or one still running after ``within`` steps, is not one.

    Args:
        env: the training env (any batch size).
        within: the most steps an episode may last (``None``: ``env.max_steps``).
        plants: plants of the episode.
        seed: seed of the copy and of the random policy.
    """
    steps = env.max_steps if within is None else min(int(within), env.max_steps)
    copy = env.with_batch(plants, seed=seed)
    policy = RandomPolicy(copy, seed=seed)
    td = copy.reset()
    running = torch.ones(copy.batch_size, dtype=torch.bool, device=copy.device)
    for _ in range(steps):
        td = copy.step(policy(td))
        done = td["next", "done"].reshape(copy.batch_size)
        if (done & running & ~td["next", "terminated"].reshape(copy.batch_size)).any():
            return False
        running = running & ~done
        if not running.any():
            return True
        td = step_mdp(td)
    return False


class NormalisedObservation(nn.Module):
    """TorchRL's ``ObservationNorm`` (``(x - loc) / scale``) on the observation tensor."""

    def __init__(self, calibration: Calibration) -> None:
        super().__init__()
        self.norm = ObservationNorm(
            loc=calibration.loc.clone(),
            scale=calibration.scale.clone(),
            in_keys=["observation"],
            standard_normal=True,
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm._apply_transform(x)


def plant_scales(
    env: EngineeringEnv, cfg, *, scaled_observation: bool = True
) -> tuple[Calibration | None, RewardScaling | None]:
    """What an agent's config ``cfg`` leaves to the plant: ``(observation, reward scaling)``.

    The calibration whose observation statistics the networks read (``None``: ``cfg.obs_scale``
    is given, ``cfg.obs_norm`` is off, or the model reads physical units,
    ``scaled_observation=False``), and the ``RewardScaling`` of the learning signal (``None``:
    a factor of 1). ``cfg.reward_scale=None`` takes the calibrated factor.
    """
    normalise = cfg.obs_norm and not cfg.obs_scale and scaled_observation
    calibration = None
    if normalise or cfg.reward_scale is None:
        calibration = calibrate(env, gamma=cfg.gamma, controller_cap=cfg.controller_cap)
    scale = calibration.reward_scale if cfg.reward_scale is None else cfg.reward_scale
    return (calibration if normalise else None), (reward_scaling(scale) if scale != 1.0 else None)


def reward_scaling(scale: float) -> RewardScaling:
    """TorchRL's ``RewardScaling`` writing ``("next", "scaled_reward") = scale * reward``."""
    return RewardScaling(
        loc=0.0,
        scale=float(scale),
        in_keys=[("next", "reward")],
        out_keys=[("next", "scaled_reward")],
    )


class InActionUnits(nn.Module):
    """A Gaussian's ``(loc, scale)`` from the network's, read in half-ranges of the action.

    ``loc = centre + half_range * loc_net`` and ``scale = half_range * scale_net``: a zero network
    output acts the middle of the bounds with a spread of half the range, whatever the units
    (kW, K, m^3/s), as a policy on actions normalised to ``[-1, 1]`` does.
    """

    def __init__(self, params: nn.Module, low: torch.Tensor, high: torch.Tensor) -> None:
        super().__init__()
        self.params = params
        low, high = torch.as_tensor(low).float(), torch.as_tensor(high).float()
        self.register_buffer("centre", (high + low) / 2)
        self.register_buffer("half_range", (high - low) / 2)

    def forward(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc, scale = self.params(observation)
        return self.centre + self.half_range * loc, self.half_range * scale
