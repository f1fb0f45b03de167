"""Deep Q-learning with TorchRL's pieces: ``DQNLoss``, a replay buffer, a target network.

The Q-network is the model ``algo.model`` names (:mod:`rl4eng.models`; default ``mlp``: an MLP
from the ``observation`` to one value per discrete action), wrapped in a ``QValueActor``; the
collector explores with TorchRL's annealed ``EGreedyModule``; transitions go to a
``TensorDictReplayBuffer`` over a ``LazyTensorStorage``; ``DQNLoss`` (double DQN optional) makes
the TD loss against a target network that ``SoftUpdate`` (Polyak averaging) or ``HardUpdate``
(periodic copy) keeps behind the online one. A model may bring a loss of its own
(:class:`~rl4eng.models.AuxiliaryLoss`), added to each gradient step's TD loss.

Unless ``obs_scale`` (a fixed per-feature scale) is given, the network reads the observation
standardised from the plant itself and the TD targets are made of rewards scaled to returns of
order one (:mod:`rl4eng.agents.normalize`). ``n_steps > 1``: TorchRL's ``MultiStep`` n-step
returns on each collected batch, bootstrapped with ``gamma ** n``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.postprocs import MultiStep
from torchrl.envs.transforms import RewardScaling
from torchrl.objectives import DQNLoss, HardUpdate, SoftUpdate

from rl4eng.agents.base import (
    Agent,
    AlgoConfig,
    anneal_epsilon,
    end_at_horizon,
    epsilon_greedy_policies,
    horizon_terminal,
    make_adam,
    set_learning_rate,
    setting,
)
from rl4eng.agents.normalize import DQN_CONTROLLER_CAP, NormalisedObservation, plant_scales
from rl4eng.agents.stack import (
    Stacked,
    clip_grad_norm_per_copy,
    load_copies_optimizers,
    optimizer_slots,
    shared_reward_scaling,
    split_buffer_state,
    split_optimizer_state,
    stack_buffer_states,
)
from rl4eng.errors import ConfigError
from rl4eng.models import QNetworkModel, get_model
from rl4eng.models.legacy import drop_alias_keys
from rl4eng.plants.env import EngineeringEnv

__all__ = ["DQNAgent", "DQNConfig"]


@dataclasses.dataclass
class DQNConfig(AlgoConfig):
    """DQN hyperparameters."""

    name: str = "dqn"
    #: frames (plant-steps) to collect in total.
    total_frames: int = setting(800_000, range="> 0")
    #: plants side by side in the collector.
    num_envs: int = setting(256, range="> 0")
    #: steps per plant in each collected batch.
    steps_per_batch: int = setting(4, range="> 0")
    #: frames between two periodic evaluations (``None``: an eighth of ``total_frames``).
    eval_interval: int | None = setting(None, range=">= 0")
    #: hidden layer sizes of the Q network.
    hidden: list[int] = setting(default_factory=lambda: [128, 128], range="each > 0")
    #: Adam learning rate at the start (annealed linearly to ``lr_end`` over ``total_frames``).
    lr: float = setting(1e-3, range="> 0")
    #: learning rate at the end of training.
    lr_end: float = setting(1e-4, range="> 0")
    #: transitions per gradient step.
    batch_size: int = setting(512, range="> 0")
    #: replay buffer capacity (transitions).
    buffer_size: int = setting(500_000, range="> 0")
    #: gradient steps after each collected batch.
    updates_per_batch: int = setting(8, range="> 0")
    #: frames collected before the first gradient step.
    learning_starts: int = setting(5_000, range=">= 0")
    #: ``"soft"`` (Polyak, rate ``tau``) or ``"hard"`` (copy every ``target_update_interval``).
    target_update: str = setting("soft", choices=("soft", "hard"))
    #: Polyak rate of the soft target update.
    tau: float = setting(0.005, range="in [0, 1]")
    #: gradient steps between hard target copies.
    target_update_interval: int = setting(500, range="> 0")
    #: use the online network to pick the bootstrap action (double DQN).
    double_dqn: bool = True
    #: TD loss: ``"l2"``, ``"smooth_l1"`` or ``"l1"``.
    loss_function: str = setting("l2", choices=("l2", "l1", "smooth_l1"))
    #: exploration rate at the start.
    epsilon: float = setting(1.0, range="in [0, 1]")
    #: exploration rate after ``epsilon_decay_frames``.
    epsilon_end: float = setting(0.02, range="in [0, 1]")
    #: frames over which epsilon decays linearly (``None``: 40% of ``total_frames``).
    epsilon_decay_frames: int | None = setting(None, range=">= 0")
    #: TD targets over this many steps (1: the one-step target).
    n_steps: int = setting(1, range="> 0")
    #: scale applied to the observation before the network (per feature; empty: none, and
    #: ``obs_norm`` decides; a plant's model may refuse it).
    obs_scale: list[float] = dataclasses.field(default_factory=list)
    #: standardise the observation with TorchRL's ``ObservationNorm`` (without ``obs_scale``,
    #: for models that take it), calibrated once from the plant (:mod:`rl4eng.agents.normalize`).
    obs_norm: bool = True
    #: the factor on the rewards of the TD targets (the reported returns stay as they are).
    #: ``None``: calibrated, ``1 / rms`` of the return-to-go of the plant's controller (a declared
    #: plant's ``pid``) or, for a plant without one, of random actions.
    reward_scale: float | None = setting(None, range="> 0")
    #: the most times the calibrated reward factor (``reward_scale=None``) of a plant's
    #: controller may be that of random actions: 6, where PPO's is 100, as the replay buffer
    #: holds the returns of DQN's exploration too (:mod:`rl4eng.agents.normalize`; 100 before
    #: 2026-12-25).
    controller_cap: float = setting(DQN_CONTROLLER_CAP, range="> 0")
    #: learn the end of an episode at the plant's time limit as the end of the objective (no
    #: value bootstrapped beyond the last step), as a finite-horizon return is scored. ``None``:
    #: the plant's ``finite_horizon`` (a declared plant: yes; the shipped plants: no).
    horizon_terminal: bool | None = None
    #: the Q-network: a ``q_network`` model of :mod:`rl4eng.models` (``mlp``, ``dueling``, or a
    #: plant's own, e.g. the market battery's ``afterstate`` and ``afterstate_plan``).
    model: str = "mlp"
    #: the model's own settings (the fields of its dataclass; ``{}``: its defaults).
    model_kwargs: dict[str, Any] = dataclasses.field(default_factory=dict)
    #: the kind of model ``model`` names (:data:`rl4eng.models.MODELS`).
    model_kind: ClassVar[str] = QNetworkModel.kind

    def __post_init__(self) -> None:
        super().__post_init__()
        self.network_model()  # an unknown model or setting is refused with the config

    def resolved(self, env: EngineeringEnv) -> DQNConfig:
        """The evaluation interval and exploration schedule derived where left ``None``."""
        cfg = super().resolved(env)
        if cfg.horizon_terminal is None:
            cfg = dataclasses.replace(cfg, horizon_terminal=horizon_terminal(env))
        if cfg.epsilon_decay_frames is None:
            cfg = dataclasses.replace(cfg, epsilon_decay_frames=int(0.4 * cfg.total_frames))
        return cfg

    def network_model(self) -> QNetworkModel:
        """The model ``model`` names, with ``model_kwargs``."""
        return get_model(self.model_kind, self.model, self.model_kwargs)

    def check_together(self, given: frozenset[str] = frozenset()) -> None:
        """A gradient step's minibatch is drawn from the replay buffer: it cannot be larger."""
        super().check_together(given)
        if self.batch_size > self.buffer_size:
            raise ConfigError(
                f"algo.batch_size={self.batch_size} is more than the replay buffer holds "
                f"(algo.buffer_size={self.buffer_size} transitions): give algo.buffer_size >= "
                f"{self.batch_size}, or a smaller algo.batch_size"
            )


class DQNAgent(Agent):
    """DQN on the env's ``observation`` (see the module docstring)."""

    name = "dqn"
    on_policy = False
    supports_continuous_actions = False

    def __init__(
        self,
        env: EngineeringEnv,
        cfg: DQNConfig,
        *,
        device,
        network: torch.nn.Module | None = None,
        copies: int = 0,
        scaling: RewardScaling | None = None,
    ) -> None:
        """``network``, ``copies`` and ``scaling`` (the copies' reward scaling): see
        :meth:`stack` (by default the agent builds and calibrates its own)."""
        super().__init__(env, cfg, device=device)
        cfg = self.cfg
        spec = env.action_spec_unbatched.to(self.device)
        model = cfg.network_model()
        #: 0: one agent; n: a stack of n independent copies (:meth:`stack`).
        self.copies = copies
        if network is None:
            network = model.build(env, cfg, device=self.device)
            # Calibrated once from the plant where the config leaves the observation's scale or
            # the reward's to it (a model that reads physical units, the afterstate's, is never
            # scaled).
            calibration, self.reward_scaling = plant_scales(
                env, cfg, scaled_observation=model.scaled_observation
            )
            if calibration is not None:
                network = torch.nn.Sequential(NormalisedObservation(calibration), network)
        else:
            self.reward_scaling = scaling
        # The Q-network (observation -> one value per action), held in a tuple: the policy
        # registers it, and a checkpoint's keys stay the policy's.
        self._network_ = (network,)
        self.eval_policy, self.exploration, self.collection_policy = epsilon_greedy_policies(
            network, in_key="observation", spec=spec, cfg=cfg, device=self.device
        )
        self.loss = DQNLoss(
            self.eval_policy,
            loss_function=cfg.loss_function,
            delay_value=True,
            double_dqn=cfg.double_dqn,
            action_space="categorical",
            reduction="none" if copies else "mean",
        )
        self.loss.make_value_estimator(gamma=cfg.gamma)
        if self.reward_scaling is not None:
            self.loss.set_keys(reward="scaled_reward")
        #: n-step returns of each collected batch (None: one-step targets).
        self.multi_step = MultiStep(cfg.gamma, cfg.n_steps) if cfg.n_steps > 1 else None
        self._stored_keys = list(self.loss.in_keys)
        if self.multi_step is not None:  # the bootstrap discount is gamma ** steps
            self._stored_keys.append("steps_to_next_obs")
        if cfg.target_update == "soft":
            self.target_updater = SoftUpdate(self.loss, tau=cfg.tau)
        else:  # "hard" (the setting's choices)
            self.target_updater = HardUpdate(
                self.loss, value_network_update_interval=cfg.target_update_interval
            )
        self.optimizer = make_adam(self.loss.parameters(), cfg.lr)
        self.replay_buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(cfg.buffer_size, device=self.device),
            # one draw per collected batch: every gradient step's minibatch (see update)
            batch_size=cfg.updates_per_batch * cfg.batch_size,
        )
        self.gradient_steps = 0
        #: the model's own loss beside the TD loss (None: the TD loss alone).
        self.auxiliary = None if copies else model.auxiliary_loss(network, cfg, device=self.device)
        self._register_load_state_dict_pre_hook(drop_alias_keys)  # checkpoints of rl4eng 0.1

    @property
    def network(self) -> torch.nn.Module:
        """The Q-network: observation -> one value per action."""
        return self._network_[0]

    @classmethod
    def stacks(cls, cfg: DQNConfig) -> bool:
        """A config stacks where its model does and brings no loss of its own."""
        model = type(cfg.network_model())
        return model.stacks and model.auxiliary_loss is QNetworkModel.auxiliary_loss

    @classmethod
    def stack(cls, agents: list[DQNAgent], env: EngineeringEnv) -> DQNAgent:
        """One agent training ``agents``' copies side by side (:mod:`rl4eng.agents.stack`).

        ``env`` is one copy's training env. The copies keep their own online and target
        networks, Adam moments and replay buffers (one storage whose items are the copies'
        transitions side by side: each gradient step draws the same positions from each copy's
        buffer); :meth:`unstack` and :meth:`buffer_state` write them back. A model with a loss
        of its own (the market battery's plan) does not stack.
        """
        first = agents[0]
        if first.auxiliary is not None:
            raise ValueError(f"algo.model={first.cfg.model} has a loss of its own: no stack")
        scaling = shared_reward_scaling(agents)
        network = Stacked([a.network for a in agents])
        stacked = cls(
            env,
            first.cfg,
            device=first.device,
            network=network,
            copies=len(agents),
            scaling=scaling,
        )
        with torch.no_grad():  # each copy's target network, stacked
            for target, ones in _target_pairs(stacked, agents):
                target.copy_(torch.stack(ones))
        slots = optimizer_slots(first.optimizer, {"network": first.network})
        stacked.optimizer = make_adam([network.stacked(n) for _, n in slots], first.cfg.lr)
        load_copies_optimizers(stacked.optimizer, agents)
        stacked.gradient_steps = first.gradient_steps
        stacked.exploration.eps.copy_(first.exploration.eps)  # a resumed schedule's rate
        if hasattr(first.target_updater, "counter"):
            stacked.target_updater.counter = first.target_updater.counter
        if len(first.replay_buffer):  # resumed copies: their buffers, side by side
            stacked.load_buffer_states([a.replay_buffer.state_dict() for a in agents])
        return stacked

    def unstack(self, agents: list[DQNAgent]) -> None:
        """Write each copy's networks, optimiser state and counters into ``agents`` (the replay
        buffers: :meth:`buffer_state`, at a checkpoint)."""
        with torch.no_grad():
            self.network.copy_into([a.network for a in agents])
            for stacked, ones in _target_pairs(self, agents):
                for i, one in enumerate(ones):
                    one.copy_(stacked[i])
        state = self.optimizer.state_dict()
        for i, agent in enumerate(agents):
            agent.optimizer.load_state_dict(split_optimizer_state(state, i))
            agent.gradient_steps = self.gradient_steps
            if hasattr(self.target_updater, "counter"):
                agent.target_updater.counter = self.target_updater.counter
            agent.exploration.eps.copy_(self.exploration.eps)

    def buffer_state(self, i: int) -> dict[str, Any]:
        """Copy ``i``'s replay buffer as its own buffer's ``state_dict`` (a checkpoint's)."""
        return split_buffer_state(self.replay_buffer.state_dict(), i)

    def load_buffer_states(self, states: list[dict[str, Any]]) -> None:
        """The copies' replay buffers (their ``state_dict`` s) into the stack's."""
        state = stack_buffer_states(states)
        self.replay_buffer.load_state_dict(state)

    def remember(self, batch: TensorDictBase) -> None:
        """Store the batch's transitions, only the entries ``DQNLoss`` reads (a smaller buffer
        and faster draws: docs/experiments/2026-12-performance.md)."""
        if self.cfg.horizon_terminal:
            batch = end_at_horizon(batch.clone(False))
        if self.auxiliary is not None:
            self.auxiliary.remember(batch)
        if self.multi_step is not None:
            batch = self.multi_step(batch.clone(False))
        if self.reward_scaling is not None:  # a new entry: the trainer reads the rewards after
            batch = self.reward_scaling(batch.clone(False))
        if self.copies:  # items of the copies' transitions side by side: (frames, copies)
            flat = batch.reshape(self.copies, -1).select(*self._stored_keys)
            flat = flat.apply(lambda x: x.transpose(0, 1), batch_size=flat.shape[::-1])
            self.replay_buffer.extend(flat)
            return
        self.replay_buffer.extend(batch.reshape(-1).select(*self._stored_keys))

    def update(self, batch: TensorDictBase, frames: int) -> dict[str, float]:
        anneal_epsilon(self.exploration, self.cfg, frames)
        lr = set_learning_rate(
            self.optimizer, self.cfg.lr, self.cfg.lr_end, self.cfg.total_frames, frames
        )
        out = {"epsilon": float(self.exploration.eps), "lr": lr}
        if frames < self.cfg.learning_starts:
            return {k: [v] * self.copies for k, v in out.items()} if self.copies else out
        # One draw for all the gradient steps: the buffer samples uniformly with replacement and
        # does not change between them, so k slices of one draw are k independent minibatches.
        steps, size = self.cfg.updates_per_batch, self.cfg.batch_size
        samples = self.replay_buffer.sample()
        extra = self.auxiliary.sample() if self.auxiliary is not None else None
        losses, extra_losses = [], []
        for step in range(steps):
            minibatch = samples[step * size : (step + 1) * size]
            if self.copies:  # (copies, size): each copy's mean, summed (its own gradient)
                minibatch = minibatch.apply(
                    lambda x: x.transpose(0, 1), batch_size=[self.copies, size]
                )
                per_copy = self.loss(minibatch)["loss"].reshape(self.copies, -1).mean(1)
                losses.append(per_copy.detach())
                loss = per_copy.sum()
            else:
                loss = self.loss(minibatch)["loss"]
                losses.append(loss.detach())
            if extra is not None:
                more = self.auxiliary.loss(extra[step * size : (step + 1) * size], self.loss)
                extra_losses.append(more.detach())
                loss = loss + more
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if self.cfg.max_grad_norm > 0 and self.copies:
                clip_grad_norm_per_copy([self.network], self.cfg.max_grad_norm)
            elif self.cfg.max_grad_norm > 0:
                torch.nn.utils.clip_grad_norm_(self.loss.parameters(), self.cfg.max_grad_norm)
            self.optimizer.step()
            self.target_updater.step()
            self.gradient_steps += 1
        if self.copies:
            per_copy = torch.stack(losses).mean(0).tolist()
            return {k: [v] * self.copies for k, v in out.items()} | {"loss_td": per_copy}
        out["loss_td"] = float(torch.stack(losses).mean())
        if extra_losses:
            out[self.auxiliary.metric] = float(torch.stack(extra_losses).mean())
        return out

    def extra_state(self) -> dict[str, Any]:
        state = {"optimizer": self.optimizer.state_dict(), "gradient_steps": self.gradient_steps}
        # HardUpdate counts the gradient steps since the last target copy in a plain attribute
        # that no state_dict holds.
        counter = getattr(self.target_updater, "counter", None)
        if counter is not None:
            state["target_updater_counter"] = int(counter)
        if self.auxiliary is not None:
            state.update(self.auxiliary.state_dict())
        return state

    def load_extra_state(self, state: dict[str, Any]) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        self.gradient_steps = int(state["gradient_steps"])
        if "target_updater_counter" in state:
            self.target_updater.counter = int(state["target_updater_counter"])
        if self.auxiliary is not None:
            self.auxiliary.load_state_dict(state)


def _target_pairs(stack: DQNAgent, agents: list[DQNAgent]):
    """Each tensor of the stack's target network with the copies' own, matched by name."""
    network = stack.network
    singles = [
        dict(a.loss.target_value_network_params.items(include_nested=True, leaves_only=True))
        for a in agents
    ]
    pairs = []
    for key, value in stack.loss.target_value_network_params.items(True, True):
        *prefix, slot = key
        own = (*prefix, *network.name_of(slot).split("."))
        pairs.append((value, [single[own] for single in singles]))
    return pairs
