"""Proximal policy optimisation with TorchRL's ``ClipPPOLoss`` and ``GAE``.

The actor is a ``ProbabilisticActor``: for a continuous action (the tank's inflow) a squashed
Gaussian (``TanhNormal``) mapped onto the action bounds, so the policy can saturate the valve the
way a bang-bang optimum does; for discrete actions a categorical distribution over the action
index. The critic is a ``ValueOperator`` on the same observation. Both networks are the model
``algo.model`` names (:mod:`rl4eng.models`; default ``mlp``: two MLPs on the scaled
observation; the varying tank's ``feedforward`` actor lives with that plant). Each collected batch
is turned into advantages by ``GAE`` once, then the clipped surrogate is optimised for ``epochs``
passes of shuffled minibatches. Evaluation uses the distribution's deterministic action (the
mode).
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from rl4eng.agents.base import Agent, AlgoConfig, make_adam, set_learning_rate
from rl4eng.models import ActorCriticModel, get_model
from rl4eng.plants.env import EngineeringEnv

__all__ = ["PPOAgent", "PPOConfig"]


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
    #: transitions per minibatch.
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

    def network_model(self) -> ActorCriticModel:
        """The model ``model`` names, with ``model_kwargs``."""
        return get_model(self.model_kind, self.model, self.model_kwargs)


class PPOAgent(Agent):
    """PPO on the env's ``observation`` (see the module docstring)."""

    name = "ppo"
    on_policy = True

    def __init__(self, env: EngineeringEnv, cfg: PPOConfig, *, device) -> None:
        super().__init__(env, cfg, device=device)
        spec = env.action_spec_unbatched.to(self.device)
        model = cfg.network_model()
        actor = model.actor(env, cfg, device=self.device)
        if env.discrete_actions:
            logits = TensorDictModule(actor, in_keys=["observation"], out_keys=["logits"])
            self.eval_policy = ProbabilisticActor(
                logits,
                in_keys=["logits"],
                spec=spec,
                distribution_class=torch.distributions.Categorical,
                return_log_prob=True,
            )
        else:
            params = TensorDictModule(actor, in_keys=["observation"], out_keys=["loc", "scale"])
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
        self.critic = ValueOperator(
            model.critic(env, cfg, device=self.device), in_keys=["observation"]
        )
        self.advantage = GAE(
            gamma=cfg.gamma, lmbda=cfg.gae_lambda, value_network=self.critic, average_gae=False
        )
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
