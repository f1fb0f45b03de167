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
from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from rl4eng.agents.base import (
    Agent,
    AlgoConfig,
    ObservationScale,
    make_adam,
    set_learning_rate,
    setting,
)
from rl4eng.agents.normalize import NormalisedObservation, calibrate, reward_scaling
from rl4eng.errors import ConfigError
from rl4eng.plants.env import EngineeringEnv

__all__ = ["FeedforwardLocation", "PPOAgent", "PPOConfig"]


@dataclasses.dataclass
class PPOConfig(AlgoConfig):
    """PPO hyperparameters."""

    name: str = "ppo"
    #: frames (plant-steps) to collect in total.
    total_frames: int = setting(409_600, range="> 0")
    #: plants side by side in the collector (``None``: a batch of about 16k frames, see
    #: ``steps_per_batch``).
    num_envs: int | None = setting(None, range="> 0")
    #: steps per plant in each batch (``None``: one whole episode, at most 256 steps).
    steps_per_batch: int | None = setting(None, range="> 0")
    #: frames between two periodic evaluations (``None``: an eighth of ``total_frames``).
    eval_interval: int | None = setting(None, range=">= 0")
    #: hidden layer sizes of the actor and of the critic.
    hidden: list[int] = setting(default_factory=lambda: [64, 64], range="each > 0")
    #: Adam learning rate at the start (annealed linearly to ``lr_end``).
    lr: float = setting(1e-3, range="> 0")
    #: learning rate at the end of training.
    lr_end: float = setting(1e-5, range="> 0")
    #: passes over each collected batch.
    epochs: int = setting(10, range="> 0")
    #: transitions per minibatch (``None``: an eighth of a batch).
    minibatch_size: int | None = setting(None, range="> 0")
    #: PPO clipping range of the probability ratio.
    clip_epsilon: float = setting(0.2, range="> 0")
    #: GAE lambda.
    gae_lambda: float = setting(0.95, range="in [0, 1]")
    #: weight of the entropy bonus.
    entropy_coeff: float = setting(0.0, range=">= 0")
    #: weight of the value loss.
    critic_coeff: float = setting(0.5, range=">= 0")
    #: normalise advantages within each minibatch.
    normalize_advantage: bool = True
    #: scale applied to the observation before the networks (per feature; empty: none, and
    #: ``obs_norm`` decides).
    obs_scale: list[float] = dataclasses.field(default_factory=list)
    #: feedforward + feedback actor (continuous actions): the policy's mean action is the env's
    #: steady-state action estimate (``env.steady_state_action_index``) plus a learnt feedback.
    feedforward: bool = False
    #: with ``feedforward``: the feedback is the env's filtered tracking error times a learnt,
    #: state-dependent gain (``env.tracking_error_index``), zero at the setpoint by construction,
    #: so that the steady state is the feedforward's (offset-free where that estimate is).
    error_gain_feedback: bool = False
    #: continuous actions: ``"normal"``, a Gaussian in the action's units whose samples (and
    #: mean, the evaluation's action) the plant clips to its bounds, as Stable-Baselines3's PPO
    #: does, so a saturating optimum (full power until the setpoint) is one the mean can reach;
    #: ``"tanh_normal"``, a Gaussian squashed onto the bounds (TorchRL's ``TanhNormal``), which
    #: reaches a bound only as its location goes to infinity.
    action_distribution: str = setting("normal", choices=("normal", "tanh_normal"))
    #: with ``error_gain_feedback``: the gain is ``softplus`` of the network's output, so the
    #: feedback always acts against the error (the env's error is measured - setpoint: a positive
    #: error lowers the action) and no weights can turn it into a positive feedback.
    corrective_gain: bool = False
    #: standardise the observation with TorchRL's ``ObservationNorm`` (without ``obs_scale``):
    #: from the observation spec's bounds, or one episode of random actions
    #: (:mod:`rl4eng.agents.normalize`), fixed thereafter (and checkpointed).
    obs_norm: bool = True
    #: continuous actions: the std of the Gaussian before the squash (pre-tanh units, 1: the
    #: action's half range) at a zero network output, i.e. at the start of training.
    initial_action_std: float = setting(1.0, range="> 0")
    #: continuous actions: one learnt std for every state (TensorDict's
    #: ``AddStateIndependentNormalScale``) rather than a second output of the actor network.
    state_independent_std: bool = False
    #: the factor on the rewards the critic learns and GAE sees (the returns it reports stay as
    #: they are); with normalised advantages it changes only the critic's value targets.
    #: ``None``: calibrated, ``1 / rms`` of the return-to-go under random actions.
    reward_scale: float | None = setting(None, range="> 0")

    def resolved(self, env: EngineeringEnv) -> PPOConfig:
        """The batch shape, evaluation interval and minibatch derived where left ``None``."""
        cfg = super().resolved(env)
        if cfg.minibatch_size is None:
            cfg = dataclasses.replace(cfg, minibatch_size=max(64, cfg.frames_per_batch // 8))
        return cfg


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
        cfg = self.cfg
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
        if cfg.feedforward and cfg.action_distribution != "tanh_normal":
            raise ConfigError(
                "algo.feedforward=true adds its feedforward before the squash of a TanhNormal: "
                "add algo.action_distribution=tanh_normal"
            )
        if cfg.corrective_gain and not cfg.error_gain_feedback:
            raise ConfigError(
                "algo.corrective_gain=true constrains the error gain: give it with "
                "algo.error_gain_feedback=true algo.feedforward=true, or algo.corrective_gain=false"
            )
        # Calibrated once from the plant (rl4eng/agents/normalize.py) where the config leaves
        # the observation's scale or the reward's to it.
        standardise = None
        if (cfg.obs_norm and not cfg.obs_scale) or cfg.reward_scale is None:
            calibration = calibrate(env, gamma=cfg.gamma)
            if cfg.obs_norm and not cfg.obs_scale:
                standardise = NormalisedObservation(calibration).to(self.device)
        reward_scale = calibration.reward_scale if cfg.reward_scale is None else cfg.reward_scale
        self.reward_scaling = reward_scaling(reward_scale) if reward_scale != 1.0 else None

        def mlp(out_features: int) -> nn.Module:
            body = MLP(
                in_features=n_obs,
                out_features=out_features,
                num_cells=list(cfg.hidden),
                activation_class=nn.Tanh,
                device=self.device,
            )
            if standardise is not None:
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
            if cfg.action_distribution == "normal":
                network = InActionUnits(network, spec.space.low, spec.space.high)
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
            if cfg.action_distribution == "normal":
                distribution: dict[str, Any] = {"distribution_class": IndependentNormal}
            else:
                distribution = {
                    "distribution_class": TanhNormal,
                    "distribution_kwargs": {"low": spec.space.low, "high": spec.space.high},
                }
            self.eval_policy = ProbabilisticActor(
                params, in_keys=["loc", "scale"], spec=spec, return_log_prob=True, **distribution
            )
        # The same actor explores (samples) in the collector and acts deterministically in
        # evaluation: the harness sets ExplorationType.DETERMINISTIC.
        self.collection_policy = self.eval_policy
        self.critic = ValueOperator(mlp(1), in_keys=["observation"])
        self.advantage = GAE(
            gamma=cfg.gamma, lmbda=cfg.gae_lambda, value_network=self.critic, average_gae=False
        )
        if self.reward_scaling is not None:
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
        if self.reward_scaling is not None:  # a new entry: the trainer reads the rewards after
            self.reward_scaling(batch)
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
