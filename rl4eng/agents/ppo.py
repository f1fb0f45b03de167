"""Proximal policy optimisation with TorchRL's ``ClipPPOLoss`` and ``GAE``.

The actor is a ``ProbabilisticActor``: for a continuous action (the tank's inflow) a squashed
Gaussian (``TanhNormal``) mapped onto the action bounds, so the policy can saturate the valve the
way a bang-bang optimum does; for discrete actions a categorical distribution over the action
index. The critic is a ``ValueOperator`` on the same observation. Each collected batch is turned
into advantages by ``GAE`` once, then the clipped surrogate is optimised for ``epochs`` passes of
shuffled minibatches. Evaluation uses the distribution's deterministic action (the mode).
With ``feedforward`` the Gaussian's location is the env's steady-state action estimate plus the
actor network's output (:class:`FeedforwardLocation`): the network learns a feedback only; with
``error_gain_feedback`` also that feedback is the tracking error times the network's output, a
learnt gain, zero at the setpoint (the steady state is the feedforward's).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import AddStateIndependentNormalScale, NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.envs import ObservationNorm
from torchrl.envs.utils import step_mdp
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from rl4eng.agents.base import (
    Agent,
    AlgoConfig,
    ObservationScale,
    make_adam,
    set_learning_rate,
)
from rl4eng.errors import ConfigError
from rl4eng.plants.env import EngineeringEnv
from rl4eng.random_policy import RandomPolicy

__all__ = ["FeedforwardLocation", "PPOAgent", "PPOConfig"]


@dataclasses.dataclass
class PPOConfig(AlgoConfig):
    """PPO hyperparameters."""

    name: str = "ppo"
    #: hidden layer sizes of the actor and of the critic.
    hidden: list[int] = dataclasses.field(default_factory=lambda: [64, 64])
    #: Adam learning rate at the start (annealed linearly to ``lr_end``).
    lr: float = 3e-4
    #: learning rate at the end of training.
    lr_end: float = 3e-4
    #: passes over each collected batch.
    epochs: int = 10
    #: transitions per minibatch (a larger value than one collected batch's frames, from a
    #: preset the command line shrinks the batch of, is the whole batch).
    minibatch_size: int = 1024
    #: PPO clipping range of the probability ratio.
    clip_epsilon: float = 0.2
    #: GAE lambda.
    gae_lambda: float = 0.95
    #: weight of the entropy bonus.
    entropy_coeff: float = 0.0
    #: weight of the value loss.
    critic_coeff: float = 0.5
    #: normalise advantages within each minibatch.
    normalize_advantage: bool = True
    #: scale applied to the observation before the networks (per feature; empty: none).
    obs_scale: list[float] = dataclasses.field(default_factory=list)
    #: feedforward + feedback actor (continuous actions): the policy's mean action is the env's
    #: steady-state action estimate (``env.steady_state_action_index``) plus a learnt feedback.
    feedforward: bool = False
    #: with ``feedforward``: the feedback is the env's filtered tracking error times a learnt,
    #: state-dependent gain (``env.tracking_error_index``), zero at the setpoint by construction,
    #: so that the steady state is the feedforward's (offset-free where that estimate is).
    error_gain_feedback: bool = False
    #: with ``error_gain_feedback``: the gain is ``softplus`` of the network's output, so the
    #: feedback always acts against the error (the env's error is measured - setpoint: a positive
    #: error lowers the action) and no weights can turn it into a positive feedback.
    corrective_gain: bool = False
    #: standardise the observation with TorchRL's ``ObservationNorm`` in place of ``obs_scale``:
    #: per-feature mean and std of one episode of the training plants under uniformly random
    #: actions (:func:`observation_statistics`), fixed thereafter (and checkpointed).
    obs_norm: bool = False
    #: continuous actions: the std of the Gaussian before the squash (pre-tanh units, 1: the
    #: action's half range) at a zero network output, i.e. at the start of training.
    initial_action_std: float = 1.0
    #: continuous actions: one learnt std for every state (TensorDict's
    #: ``AddStateIndependentNormalScale``) rather than a second output of the actor network.
    state_independent_std: bool = False
    #: the factor on the rewards the critic learns and GAE sees (the returns it reports stay as
    #: they are); with normalised advantages it changes only the critic's value targets.
    reward_scale: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.obs_norm and self.obs_scale:
            raise ConfigError(
                "algo.obs_norm=true replaces algo.obs_scale: give algo.obs_scale=[] with it"
            )

    def check_together(self, given: frozenset[str] = frozenset()) -> None:
        """A minibatch is a slice of one collected batch: asking for a larger one is refused.

        Only when ``algo.minibatch_size`` is ``given`` (on the command line): a preset's (or the
        default's) minibatch met by a smaller batch the command line asks for (a quick run's
        ``algo.num_envs=8``) is the whole batch, as it always was.
        """
        super().check_together(given)
        if "minibatch_size" in given and self.minibatch_size > self.frames_per_batch:
            raise ConfigError(
                f"algo.minibatch_size={self.minibatch_size} is more than the "
                f"{self.frames_per_batch} frames of one collected batch (algo.num_envs="
                f"{self.num_envs} x algo.steps_per_batch={self.steps_per_batch}): give "
                f"algo.minibatch_size <= {self.frames_per_batch}, or collect more per batch"
            )


def observation_statistics(
    env: EngineeringEnv, *, plants: int = 256, seed: int = 0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-feature mean and std of the observation over one episode of ``plants`` plants.

    Run on a copy of ``env`` (:meth:`~EngineeringEnv.with_batch`, its own ``seed``) under
    uniformly random actions (:class:`~rl4eng.random_policy.RandomPolicy`, its own generator):
    the training env and the global random state are untouched, and the same env config always
    gives the same statistics.
    """
    calibration = env.with_batch(plants, seed=seed)
    policy = RandomPolicy(calibration, seed=seed)
    td = calibration.reset()
    seen = []
    for _ in range(calibration.max_steps):
        seen.append(td["observation"])
        td = step_mdp(calibration.step(policy(td)))
    observations = torch.cat(seen).reshape(-1, seen[0].shape[-1])
    return observations.mean(0), observations.std(0)


class StandardisedObservation(nn.Module):
    """TorchRL's ``ObservationNorm`` (``(x - mean) / std``) on the observation tensor."""

    def __init__(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        super().__init__()
        self.norm = ObservationNorm(
            loc=mean, scale=std, in_keys=["observation"], standard_normal=True, eps=1e-6
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm._apply_transform(x)


class FeedforwardLocation(nn.Module):
    """The Gaussian's location as a feedforward plus a learnt feedback, before the squash.

    ``TanhNormal`` (``tanh_loc=False``, TorchRL's default) acts deterministically with
    ``low + (high - low) (tanh(loc) + 1) / 2``. This module adds to the network's ``loc`` the
    pre-squash image of the observed feedforward action ``u_ff``,
    ``atanh(2 (u_ff - low) / (high - low) - 1)``, clamped away from the bounds, so that a zero
    feedback acts ``u_ff`` (clipped to ``[low, high]``) and the network learns only the
    correction: a control engineer's feedforward + feedback. With ``error_index`` the feedback is
    ``error * gain(observation)``, the network's output a state-dependent gain on the observed
    tracking error: zero at the setpoint whatever the weights.

    Args:
        params: maps the observation to ``(loc, scale)`` (the network and its
            ``NormalParamExtractor``).
        index: where the feedforward action is in the observation (unscaled, action units).
        low: the action's lower bound.
        high: the action's upper bound.
        error_index: where the tracking error is in the observation (unscaled); ``None``: the
            network's output is the feedback itself.
        corrective: with ``error_index``, the feedback is ``-softplus(output) * error``: a
            non-negative gain on the error (measured - setpoint), always corrective.
    """

    #: how close to +-1 the feedforward's squashed image may get (atanh(1 - 1e-4) = 4.95).
    margin = 1e-4

    def __init__(
        self,
        params: nn.Module,
        index: int,
        low: torch.Tensor,
        high: torch.Tensor,
        error_index: int | None = None,
        corrective: bool = False,
    ):
        super().__init__()
        self.corrective = bool(corrective)
        self.params = params
        self.index = int(index)
        self.error_index = error_index
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32).clone())
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32).clone())

    def forward(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc, scale = self.params(observation)
        if self.error_index is not None:
            if self.corrective:
                loc = -nn.functional.softplus(loc)
            loc = loc * observation[..., self.error_index : self.error_index + 1]
        feedforward = observation[..., self.index : self.index + 1]
        squashed = 2.0 * (feedforward - self.low) / (self.high - self.low) - 1.0
        squashed = squashed.clamp(-1.0 + self.margin, 1.0 - self.margin)
        return loc + torch.atanh(squashed), scale


class PPOAgent(Agent):
    """PPO on the env's ``observation`` (see the module docstring)."""

    name = "ppo"
    on_policy = True

    def __init__(self, env: EngineeringEnv, cfg: PPOConfig, *, device) -> None:
        super().__init__(env, cfg, device=device)
        n_obs = env.observation_spec["observation"].shape[-1]
        spec = env.action_spec_unbatched.to(self.device)

        feedforward_index = env.steady_state_action_index if cfg.feedforward else None
        if cfg.feedforward and (env.discrete_actions or feedforward_index is None):
            # Name every option of the actor that is on, so that one fix is enough.
            off = " ".join(
                f"algo.{name}=false"
                for name in ("feedforward", "error_gain_feedback", "corrective_gain")
                if getattr(cfg, name)
            )
            raise ConfigError(
                "algo.feedforward=true needs an env that observes its steady-state action, "
                f"which env={env.name} here does not: use env.observer=true (continuous actions) "
                f"or {off}"
            )
        error_index = env.tracking_error_index if cfg.error_gain_feedback else None
        if cfg.error_gain_feedback and (feedforward_index is None or error_index is None):
            raise ConfigError(
                "algo.error_gain_feedback=true needs algo.feedforward=true and an env that "
                f"observes its tracking error, which env={env.name} here does not: use "
                "env.observer=true with algo.feedforward=true, or algo.error_gain_feedback=false"
            )
        if cfg.corrective_gain and not cfg.error_gain_feedback:
            raise ConfigError(
                "algo.corrective_gain=true constrains the error gain: give it with "
                "algo.error_gain_feedback=true algo.feedforward=true, or algo.corrective_gain=false"
            )
        if cfg.obs_norm:
            mean, std = observation_statistics(env)
            standardise = StandardisedObservation(mean.to(self.device), std.to(self.device))

        def mlp(out_features: int) -> nn.Module:
            body = MLP(
                in_features=n_obs,
                out_features=out_features,
                num_cells=list(cfg.hidden),
                activation_class=nn.Tanh,
                device=self.device,
            )
            if cfg.obs_norm:
                return nn.Sequential(standardise, body)
            return nn.Sequential(ObservationScale(cfg.obs_scale, env, self.device), body)

        if env.discrete_actions:
            logits = TensorDictModule(
                mlp(env.n_actions), in_keys=["observation"], out_keys=["logits"]
            )
            self.eval_policy = ProbabilisticActor(
                logits,
                in_keys=["logits"],
                spec=spec,
                distribution_class=torch.distributions.Categorical,
                return_log_prob=True,
            )
        else:
            n_act = spec.shape[-1]
            # softplus shifted to give initial_action_std at a zero input (1.0: TorchRL's default).
            std_mapping = f"biased_softplus_{cfg.initial_action_std}"
            if cfg.state_independent_std:
                head = AddStateIndependentNormalScale(
                    n_act, scale_mapping=std_mapping, device=self.device
                )
                network: nn.Module = nn.Sequential(mlp(n_act), head)
            else:
                head = NormalParamExtractor(scale_mapping=std_mapping)
                network = nn.Sequential(mlp(2 * n_act), head)
            if feedforward_index is not None:
                network = FeedforwardLocation(
                    network,
                    feedforward_index,
                    spec.space.low,
                    spec.space.high,
                    error_index,
                    corrective=cfg.corrective_gain,
                )
            params = TensorDictModule(
                network,
                in_keys=["observation"],
                out_keys=["loc", "scale"],
            )
            self.eval_policy = ProbabilisticActor(
                params,
                in_keys=["loc", "scale"],
                spec=spec,
                distribution_class=TanhNormal,
                distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
                return_log_prob=True,
            )
        # The same actor explores (samples) in the collector and acts deterministically in
        # evaluation: the harness sets ExplorationType.DETERMINISTIC.
        self.collection_policy = self.eval_policy
        self.critic = ValueOperator(mlp(1), in_keys=["observation"])
        self.advantage = GAE(
            gamma=cfg.gamma, lmbda=cfg.gae_lambda, value_network=self.critic, average_gae=False
        )
        if cfg.reward_scale != 1.0:
            self.advantage.set_keys(reward="scaled_reward")
        self.loss = ClipPPOLoss(
            self.eval_policy,
            self.critic,
            clip_epsilon=cfg.clip_epsilon,
            entropy_bonus=cfg.entropy_coeff > 0,
            entropy_coeff=cfg.entropy_coeff,
            critic_coeff=cfg.critic_coeff,
            normalize_advantage=cfg.normalize_advantage,
            loss_critic_type="smooth_l1",
        )
        self.optimizer = make_adam(self.loss.parameters(), cfg.lr)
        keys = self.loss.tensor_keys
        self._loss_keys = [*self.loss.in_keys, keys.advantage, keys.value_target]
        self.generator = torch.Generator(device="cpu")
        self.generator.manual_seed(0)

    def update(self, batch: TensorDictBase, frames: int) -> dict[str, float]:
        cfg = self.cfg
        lr = set_learning_rate(self.optimizer, cfg.lr, cfg.lr_end, cfg.total_frames, frames)
        if cfg.reward_scale != 1.0:  # a new entry: the trainer reads the rewards afterwards
            batch.set(("next", "scaled_reward"), batch["next", "reward"] * cfg.reward_scale)
        with torch.no_grad():
            self.advantage(batch)
        # Only the entries the loss reads; each epoch gathers them once in a shuffled order and
        # its minibatches are contiguous slices (views) of that: the same minibatches as
        # indexing the whole batch per minibatch, without copying the collector's other entries.
        # Not TorchRL's SamplerWithoutReplacement: it draws from the global generator, and this
        # permutation comes from the agent's own (checkpointed) one, which exact resume needs.
        keys = self._loss_keys
        flat = batch.reshape(-1).select(*keys, strict=False)
        n = flat.shape[0]
        size = min(cfg.minibatch_size, n)
        totals: dict[str, list[torch.Tensor]] = {}
        for _ in range(cfg.epochs):
            order = torch.randperm(n, generator=self.generator).to(flat.device)
            shuffled = flat[order]
            for start in range(0, n - size + 1, size):
                minibatch = shuffled[start : start + size]
                losses = self.loss(minibatch)
                loss = losses["loss_objective"] + losses["loss_critic"]
                if "loss_entropy" in losses:
                    loss = loss + losses["loss_entropy"]
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                if cfg.max_grad_norm > 0:
                    torch.nn.utils.clip_grad_norm_(self.loss.parameters(), cfg.max_grad_norm)
                self.optimizer.step()
                for key in ("loss_objective", "loss_critic", "entropy"):
                    if key in losses:
                        totals.setdefault(key, []).append(losses[key].detach())
        out = {k: float(torch.stack(v).mean()) for k, v in totals.items()}
        out["lr"] = lr
        return out

    def extra_state(self) -> dict[str, Any]:
        return {"optimizer": self.optimizer.state_dict(), "generator": self.generator.get_state()}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
