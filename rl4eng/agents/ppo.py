"""Proximal policy optimisation with TorchRL's ``ClipPPOLoss`` and ``GAE``.

The actor is a ``ProbabilisticActor``: for a continuous action (the tank's inflow) a Gaussian in
the action's units whose samples the plant clips to its bounds (``action_distribution=normal``,
as Stable-Baselines3's PPO: the mean reaches a saturating optimum's bound) or one squashed onto
the bounds (``tanh_normal``, TorchRL's ``TanhNormal``); for discrete actions a categorical
distribution over the action index. Unless ``obs_scale`` is given, the networks read the
observation standardised from the plant itself and the critic learns rewards scaled to returns
of order one (:mod:`rl4eng.agents.normalize`). The critic is a ``ValueOperator`` on the same
observation. Both networks are the model ``algo.model`` names (:mod:`rl4eng.models`; default ``mlp``: two MLPs on the scaled
observation; the varying tank's ``feedforward`` actor lives with that plant). Each collected batch
is turned into advantages by ``GAE`` once, then the clipped surrogate is optimised for ``epochs``
passes of shuffled minibatches. Evaluation uses the distribution's deterministic action (the
mode). Unless ``gamma`` is given, GAE discounts by 0.99, or not at all on a plant whose every
episode ends in a terminal state within 100 steps, the discount's horizon (the battery's day):
there the objective is the undiscounted sum to the end, and a discount would reward acting early
for its own sake (:func:`~rl4eng.agents.normalize.episodes_end_terminal`).
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs.transforms import RewardScaling
from torchrl.modules import IndependentNormal, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from rl4eng.agents.base import (
    Agent,
    AlgoConfig,
    end_at_horizon,
    horizon_terminal,
    make_adam,
    set_learning_rate,
    setting,
)
from rl4eng.agents.normalize import (
    CONTROLLER_FACTOR_CAP,
    InActionUnits,
    NormalisedObservation,
    episodes_end_terminal,
    plant_scales,
)
from rl4eng.agents.stack import (
    Stacked,
    clip_grad_norm_per_copy,
    load_copies_optimizers,
    optimizer_slots,
    shared_reward_scaling,
    split_optimizer_state,
)
from rl4eng.errors import ConfigError
from rl4eng.models import ActorCriticModel, get_model
from rl4eng.plants.env import EngineeringEnv

__all__ = ["DISCOUNT", "MINIBATCH", "PPOAgent", "PPOConfig"]

#: the discount where the plant's episodes do not all end terminal within ``1 / (1 - DISCOUNT)``
#: steps (:meth:`PPOConfig.resolved`).
DISCOUNT = 0.99

#: transitions per minibatch where ``minibatch_size`` is ``None`` (a plant without a preset: 24
#: to 36 gradient steps per pass over a batch of 12k-18k frames; an eighth of the batch, as
#: before 2026-12-25, left PPO far short of its quality on the declared plants: the tuning page).
MINIBATCH = 512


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
    #: discount factor in [0, 1] (``None``: 1 where every episode of the plant ends in a
    #: terminal state within 100 steps, whose objective is the undiscounted sum up to it; else
    #: 0.99).
    gamma: float | None = setting(None, range="in [0, 1]")
    #: hidden layer sizes of the actor and of the critic.
    hidden: list[int] = setting(default_factory=lambda: [64, 64], range="each > 0")
    #: Adam learning rate at the start (annealed linearly to ``lr_end``). The shipped plants'
    #: presets set their own (``conf/env_algo``).
    lr: float = setting(3e-3, range="> 0")
    #: learning rate at the end of training.
    lr_end: float = setting(1e-5, range="> 0")
    #: passes over each collected batch.
    epochs: int = setting(10, range="> 0")
    #: transitions per minibatch (``None``: 512, ``MINIBATCH``, or the whole batch if smaller).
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
    #: standardise the observation with TorchRL's ``ObservationNorm`` (without ``obs_scale``):
    #: from the observation spec's bounds, or one episode of random actions
    #: (:mod:`rl4eng.agents.normalize`), fixed thereafter (and checkpointed).
    obs_norm: bool = True
    #: the factor on the rewards the critic learns and GAE sees (the returns it reports stay as
    #: they are); with normalised advantages it changes only the critic's value targets.
    #: ``None``: calibrated, ``1 / rms`` of the return-to-go of the plant's controller (a declared
    #: plant's ``pid``) or, for a plant without one, of random actions.
    reward_scale: float | None = setting(None, range="> 0")
    #: the most times the calibrated reward factor (``reward_scale=None``) of a plant's
    #: controller may be that of random actions (:mod:`rl4eng.agents.normalize`).
    controller_cap: float = setting(CONTROLLER_FACTOR_CAP, range="> 0")
    #: learn the end of an episode at the plant's time limit as the end of the objective (no
    #: value bootstrapped beyond the last step), as a finite-horizon return is scored. ``None``:
    #: the plant's ``finite_horizon`` (a declared plant: yes; the shipped plants: no).
    horizon_terminal: bool | None = None
    #: continuous actions: ``"normal"``, a Gaussian in the action's units clipped by the plant
    #: (as SB3's PPO: a saturating optimum is one the mean reaches), or ``"tanh_normal"``, one
    #: squashed onto the bounds. ``None``: the model's first choice (``normal`` for ``mlp``).
    action_distribution: str | None = setting(None, choices=("normal", "tanh_normal"))
    #: the actor and critic: an ``actor_critic`` model of :mod:`rl4eng.models` (``mlp``, or a
    #: plant's own, e.g. the varying tank's ``feedforward`` actor).
    model: str = "mlp"
    #: the model's own settings (the fields of its dataclass; ``{}``: its defaults).
    model_kwargs: dict[str, Any] = dataclasses.field(default_factory=dict)
    #: the kind of model ``model`` names (:data:`rl4eng.models.MODELS`).
    model_kind: ClassVar[str] = ActorCriticModel.kind

    def __post_init__(self) -> None:
        super().__post_init__()
        self.network_model()  # an unknown model or setting is refused with the config

    def resolved(self, env: EngineeringEnv) -> PPOConfig:
        """The batch shape, evaluation interval, discount, minibatch and distribution if ``None``."""
        cfg = super().resolved(env)
        if cfg.horizon_terminal is None:
            cfg = dataclasses.replace(cfg, horizon_terminal=horizon_terminal(env))
        if cfg.gamma is None:
            # The discount bounds the horizon the critic predicts to about 1 / (1 - gamma)
            # steps. A plant whose every episode ends terminal within it needs no bound, and a
            # discount there trades the objective for earlier rewards: on the battery it made
            # discharging at 6 h (where 0.99 ** h * price first peaks) a plateau a seed never
            # left. A longer episode keeps it (the market battery's week learnt worse at 1).
            horizon = round(1 / (1 - DISCOUNT))
            terminal = (cfg.horizon_terminal and env.max_steps <= horizon) or episodes_end_terminal(
                env, within=horizon
            )
            cfg = dataclasses.replace(cfg, gamma=1.0 if terminal else DISCOUNT)
        if cfg.minibatch_size is None:
            minibatch = min(MINIBATCH, cfg.frames_per_batch)
            cfg = dataclasses.replace(cfg, minibatch_size=minibatch)
        if cfg.action_distribution is None:
            distribution = cfg.network_model().action_distributions[0]
            cfg = dataclasses.replace(cfg, action_distribution=distribution)
        return cfg

    def check_together(self, given: frozenset[str] = frozenset()) -> None:
        """A minibatch is a slice of one batch: a larger ``algo.minibatch_size`` given on the
        command line is refused (a preset's, or one above a batch the plant sizes, is the batch).
        """
        super().check_together(given)
        derived = None in (self.num_envs, self.steps_per_batch)  # the plant sizes the batch
        if (
            "minibatch_size" in given
            and not derived
            and self.minibatch_size > self.frames_per_batch
        ):
            raise ConfigError(
                f"algo.minibatch_size={self.minibatch_size} is more than the "
                f"{self.frames_per_batch} frames of one collected batch (algo.num_envs="
                f"{self.num_envs} x algo.steps_per_batch={self.steps_per_batch}): give "
                f"algo.minibatch_size <= {self.frames_per_batch}, or collect more per batch"
            )

    def network_model(self) -> ActorCriticModel:
        """The model ``model`` names, with ``model_kwargs``."""
        return get_model(self.model_kind, self.model, self.model_kwargs)


class PPOAgent(Agent):
    """PPO on the env's ``observation`` (see the module docstring)."""

    name = "ppo"
    on_policy = True

    def __init__(
        self,
        env: EngineeringEnv,
        cfg: PPOConfig,
        *,
        device,
        networks: tuple[nn.Module, nn.Module] | None = None,
        copies: int = 0,
        scaling: RewardScaling | None = None,
    ) -> None:
        """``networks``, ``copies`` and ``scaling`` (the copies' reward scaling): see
        :meth:`stack` (by default the agent builds and calibrates its own)."""
        super().__init__(env, cfg, device=device)
        cfg = self.cfg
        spec = env.action_spec_unbatched.to(self.device)
        #: 0: one agent; n: a stack of n independent copies (:meth:`stack`).
        self.copies = copies
        if networks is None:
            networks = self._build_networks(env)
        else:
            self.reward_scaling = scaling
        # The actor's network (observation -> the distribution's parameters) and the critic's:
        # held in a tuple, not as submodules of their own (the policy and critic register them,
        # and a checkpoint's keys stay those of the policy and critic).
        self._networks_ = tuple(networks)
        if env.discrete_actions:
            logits = TensorDictModule(self.actor_net, in_keys=["observation"], out_keys=["logits"])
            self.eval_policy = ProbabilisticActor(
                logits,
                in_keys=["logits"],
                spec=spec,
                distribution_class=torch.distributions.Categorical,
                return_log_prob=True,
            )
        else:
            if cfg.action_distribution == "normal":
                distribution: dict[str, Any] = {"distribution_class": IndependentNormal}
            else:
                distribution = {
                    "distribution_class": TanhNormal,
                    "distribution_kwargs": {"low": spec.space.low, "high": spec.space.high},
                }
            params = TensorDictModule(
                self.actor_net, in_keys=["observation"], out_keys=["loc", "scale"]
            )
            self.eval_policy = ProbabilisticActor(
                params, in_keys=["loc", "scale"], spec=spec, return_log_prob=True, **distribution
            )
        # The same actor samples in the collector and acts by its mode in evaluation.
        self.collection_policy = self.eval_policy
        self.critic = ValueOperator(self.critic_net, in_keys=["observation"])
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
            # a stack's minibatch is (copies, size): each copy's advantages on their own
            normalize_advantage_exclude_dims=(0,) if copies else (),
            reduction="none" if copies else "mean",
            loss_critic_type="smooth_l1",
        )
        self.optimizer = make_adam(self.loss.parameters(), cfg.lr)
        keys = self.loss.tensor_keys
        self._loss_keys = [*self.loss.in_keys, keys.advantage, keys.value_target]
        self.generator = torch.Generator(device="cpu").manual_seed(0)  # minibatch order

    def _build_networks(self, env: EngineeringEnv) -> tuple[nn.Module, nn.Module]:
        """The actor's and the critic's networks of the config's model, on the scaled plant."""
        cfg = self.cfg
        model = cfg.network_model()
        if not env.discrete_actions and cfg.action_distribution not in model.action_distributions:
            raise ConfigError(
                f"algo.model={cfg.model} acts through "
                f"{' or '.join(model.action_distributions)}: add "
                f"algo.action_distribution={model.action_distributions[0]}"
            )
        # Calibrated once from the plant where the config leaves the scales to it (a model that
        # reads physical units is never scaled).
        calibration, self.reward_scaling = plant_scales(
            env, cfg, scaled_observation=model.scaled_observation
        )

        def standardised(network: nn.Module) -> nn.Module:
            if calibration is None:
                return network
            return nn.Sequential(NormalisedObservation(calibration).to(self.device), network)

        actor = standardised(model.actor(env, cfg, device=self.device))
        if not env.discrete_actions and cfg.action_distribution == "normal":
            spec = env.action_spec_unbatched.to(self.device)
            actor = InActionUnits(actor, spec.space.low, spec.space.high)
        return actor, standardised(model.critic(env, cfg, device=self.device))

    def update(self, batch: TensorDictBase, frames: int) -> dict[str, float]:
        cfg = self.cfg
        lr = set_learning_rate(self.optimizer, cfg.lr, cfg.lr_end, cfg.total_frames, frames)
        if cfg.horizon_terminal:
            end_at_horizon(batch)
        if self.reward_scaling is not None:  # a new entry: the trainer reads the rewards after
            self.reward_scaling(batch)
        with torch.no_grad():
            self.advantage(batch)
        # Only the entries the loss reads, shuffled once per epoch; minibatches are slices of it.
        # Not TorchRL's SamplerWithoutReplacement: it draws from the global generator, and exact
        # resume needs the agent's own (checkpointed) one.
        keys = self._loss_keys
        copies = self.copies
        # A stack's batch is (copies, plants, steps): each copy's minibatches are its own frames
        # (in the order a copy alone would take them).
        flat = batch.reshape(copies or 1, -1).select(*keys, strict=False)
        if not copies:
            flat = flat[0]
        n = flat.shape[-1] if copies else flat.shape[0]
        size = min(cfg.minibatch_size, n)
        totals: dict[str, list[torch.Tensor]] = {}
        for _ in range(cfg.epochs):
            order = torch.randperm(n, generator=self.generator).to(flat.device)
            shuffled = flat[:, order] if copies else flat[order]
            for start in range(0, n - size + 1, size):
                if copies:
                    losses = self._stack_losses(shuffled[:, start : start + size])
                else:
                    losses = self.loss(shuffled[start : start + size])
                loss = losses["loss_objective"] + losses["loss_critic"]
                if "loss_entropy" in losses:
                    loss = loss + losses["loss_entropy"]
                self.optimizer.zero_grad(set_to_none=True)
                # a stack's loss is the sum of its copies' (each copy's gradient is its own)
                (loss.sum() if copies else loss).backward()
                if cfg.max_grad_norm > 0 and copies:
                    clip_grad_norm_per_copy(self.networks(), cfg.max_grad_norm)
                elif cfg.max_grad_norm > 0:
                    torch.nn.utils.clip_grad_norm_(self.loss.parameters(), cfg.max_grad_norm)
                self.optimizer.step()
                for key in ("loss_objective", "loss_critic", "entropy"):
                    if key in losses:
                        totals.setdefault(key, []).append(losses[key].detach())
        if copies:  # per copy
            out = {k: torch.stack(v).mean(0).tolist() for k, v in totals.items()}
            out["lr"] = [lr] * copies
            return out
        out = {k: float(torch.stack(v).mean()) for k, v in totals.items()}
        out["lr"] = lr
        return out

    def _stack_losses(self, minibatch: TensorDictBase) -> dict[str, torch.Tensor]:
        """A stack's losses on its ``(copies, size)`` minibatch: each term's mean per copy."""
        losses = self.loss(minibatch)
        out = {
            key: value.reshape(self.copies, -1).mean(1)
            for key, value in losses.items()
            if key in ("loss_objective", "loss_critic", "loss_entropy")
        }
        if "loss_entropy" in out:  # the logged entropy is one mean: each copy's from its loss
            out["entropy"] = -out["loss_entropy"].detach() / self.cfg.entropy_coeff
        return out

    @property
    def actor_net(self) -> nn.Module:
        """The actor's network: observation -> the distribution's parameters (or logits)."""
        return self._networks_[0]

    @property
    def critic_net(self) -> nn.Module:
        """The critic's network: observation -> value."""
        return self._networks_[1]

    def networks(self) -> list[nn.Module]:
        """The networks the agent trains: the actor's and the critic's."""
        return list(self._networks_)

    @classmethod
    def stacks(cls, cfg: PPOConfig) -> bool:
        """A config stacks where its model does (its networks called through ``torch.vmap``)."""
        return type(cfg.network_model()).stacks

    @classmethod
    def stack(cls, agents: list[PPOAgent], env: EngineeringEnv) -> PPOAgent:
        """One agent training ``agents``' copies side by side (:mod:`rl4eng.agents.stack`).

        ``env`` is one copy's training env (the stack's batches are ``(len(agents), plants,
        steps)``: copy ``i`` acts on, and learns from, the plants ``[i]``). The copies keep their own weights, optimiser
        state and calibration; :meth:`unstack` writes them back into ``agents``.
        """
        first = agents[0]
        scaling = shared_reward_scaling(agents)
        networks = (Stacked([a.actor_net for a in agents]), Stacked([a.critic_net for a in agents]))
        stacked = cls(
            env,
            first.cfg,
            device=first.device,
            networks=networks,
            copies=len(agents),
            scaling=scaling,
        )
        stacks = {"actor": stacked.actor_net, "critic": stacked.critic_net}
        singles = {"actor": first.actor_net, "critic": first.critic_net}
        slots = optimizer_slots(first.optimizer, singles)
        stacked.optimizer = make_adam([stacks[k].stacked(n) for k, n in slots], first.cfg.lr)
        load_copies_optimizers(stacked.optimizer, agents)
        stacked.generator.set_state(first.generator.get_state())
        return stacked

    def unstack(self, agents: list[PPOAgent]) -> None:
        """Write each copy's weights, optimiser state and minibatch generator into ``agents``."""
        self.actor_net.copy_into([a.actor_net for a in agents])
        self.critic_net.copy_into([a.critic_net for a in agents])
        state = self.optimizer.state_dict()
        for i, agent in enumerate(agents):
            agent.optimizer.load_state_dict(split_optimizer_state(state, i))
            agent.generator.set_state(self.generator.get_state())

    def extra_state(self) -> dict[str, Any]:
        return {"optimizer": self.optimizer.state_dict(), "generator": self.generator.get_state()}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
