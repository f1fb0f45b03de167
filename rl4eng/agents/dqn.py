"""Deep Q-learning with TorchRL's pieces: ``DQNLoss``, a replay buffer, a target network.

An MLP maps the ``observation`` to one value per discrete action (``QValueActor``); the collector
explores with TorchRL's annealed ``EGreedyModule``; transitions go to a
``TensorDictReplayBuffer`` over a ``LazyTensorStorage``; ``DQNLoss`` (double DQN optional) makes
the TD loss against a target network that ``SoftUpdate`` (Polyak averaging) or ``HardUpdate``
(periodic copy) keeps behind the online one.

Opt-in, off by default (the chapter plants' settings do not use them): ``dueling`` (TorchRL's
``DuelingMlpDQNet``: a shared trunk, then a state value and per-action advantages),
``afterstate`` (a network the plant builds, e.g. the market battery's hour's reward plus a
learnt afterstate value) and ``n_steps`` (TorchRL's ``MultiStep`` on each collected batch:
n-step returns, bootstrapped with ``gamma ** n``; transitions near the end of a batch look ahead
fewer steps) and ``obs_scale`` (a fixed per-feature scale of the observation, as PPO's). With
the plant's planning network (``afterstate_plan``), ``afterstate_plan_terminal_td`` adds a
second TD loss for its terminal value: pairs of an observation and the one where its plan's
horizon ends, kept from the collected batches in a replay buffer of their own.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.postprocs import MultiStep
from torchrl.modules import MLP
from torchrl.modules.models.models import DuelingMlpDQNet
from torchrl.objectives import DQNLoss, HardUpdate, SoftUpdate

from rl4eng.agents.base import (
    Agent,
    AlgoConfig,
    IncompatibleEnv,
    ObservationScale,
    anneal_epsilon,
    epsilon_greedy_policies,
    make_adam,
    set_learning_rate,
)
from rl4eng.errors import ConfigError
from rl4eng.plants.env import EngineeringEnv

__all__ = ["DQNAgent", "DQNConfig"]


@dataclasses.dataclass
class DQNConfig(AlgoConfig):
    """DQN hyperparameters."""

    name: str = "dqn"
    #: hidden layer sizes of the Q network.
    hidden: list[int] = dataclasses.field(default_factory=lambda: [64, 64])
    #: Adam learning rate at the start (annealed linearly to ``lr_end`` over ``total_frames``).
    lr: float = 1e-3
    #: learning rate at the end of training.
    lr_end: float = 1e-3
    #: transitions per gradient step.
    batch_size: int = 256
    #: replay buffer capacity (transitions).
    buffer_size: int = 100_000
    #: gradient steps after each collected batch.
    updates_per_batch: int = 1
    #: frames collected before the first gradient step.
    learning_starts: int = 1_000
    #: ``"soft"`` (Polyak, rate ``tau``) or ``"hard"`` (copy every ``target_update_interval``).
    target_update: str = "soft"
    #: Polyak rate of the soft target update.
    tau: float = 0.01
    #: gradient steps between hard target copies.
    target_update_interval: int = 500
    #: use the online network to pick the bootstrap action (double DQN).
    double_dqn: bool = True
    #: TD loss: ``"l2"``, ``"smooth_l1"`` or ``"l1"``.
    loss_function: str = "l2"
    #: exploration rate at the start.
    epsilon: float = 1.0
    #: exploration rate after ``epsilon_decay_frames``.
    epsilon_end: float = 0.05
    #: frames over which epsilon decays linearly.
    epsilon_decay_frames: int = 20_000
    #: a dueling network (value + advantages on a shared trunk of ``hidden``) instead of an MLP.
    dueling: bool = False
    #: TD targets over this many steps (1: the one-step target).
    n_steps: int = 1
    #: the plant's physics-aware network instead (``env.afterstate_q_network``): the hour's
    #: reward computed from the observation plus a learnt value of the state after the action.
    afterstate: bool = False
    #: with ``afterstate``: 0, the value of the state after the action is an MLP of it; K > 0,
    #: it is piecewise linear in the charge over K segments (the plant's network decides how).
    afterstate_segments: int = 0
    #: with ``afterstate``: the value after the action is the exact DP over the next hours'
    #: prices the observation holds plus a learnt terminal value (the plant's network).
    afterstate_plan: bool = False
    #: with ``afterstate_plan``: add a learnt per-action correction to the plan's action values
    #: (an MLP of the observation and the plan's action values, zero at the start).
    afterstate_plan_correction: bool = False
    #: with ``afterstate_plan``: plan over this many of the hours after this one (0: all the
    #: observation holds; 23 in ``day_ahead`` mode plans the same 24 h as the 24 h ``mpc``).
    afterstate_plan_hours: int = 0
    #: with ``afterstate_plan``: also learn the plan's terminal value by its own TD target: for
    #: every charge, the network's value of the state where the plan's horizon ends (its hours
    #: + 1 later, same episode; pairs kept from the collected batches, their own replay buffer).
    afterstate_plan_terminal_td: bool = False
    #: scale applied to the observation before the network (per feature; empty: none, and no
    #: scaling layer, as the chapter plants' DQN has; not with ``afterstate``, which reads the
    #: observation's physical units).
    obs_scale: list[float] = dataclasses.field(default_factory=list)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.afterstate_plan and not self.afterstate:
            raise ConfigError("algo.afterstate_plan=true needs algo.afterstate=true: add it")
        if self.afterstate_plan_correction and not self.afterstate_plan:
            raise ConfigError(
                "algo.afterstate_plan_correction=true needs algo.afterstate_plan=true: add it"
            )
        if self.afterstate_plan_hours and not self.afterstate_plan:
            raise ConfigError(
                "algo.afterstate_plan_hours needs algo.afterstate_plan=true: add it, or drop "
                "algo.afterstate_plan_hours"
            )
        if self.afterstate_plan_terminal_td and not self.afterstate_plan:
            raise ConfigError(
                "algo.afterstate_plan_terminal_td=true needs algo.afterstate_plan=true: add it"
            )
        if self.afterstate_plan_hours < 0:
            raise ConfigError(
                f"algo.afterstate_plan_hours={self.afterstate_plan_hours} is invalid: give 0 "
                "(all the hours the observation holds) or a positive number of hours"
            )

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
    needs_discrete_actions = True

    def __init__(self, env: EngineeringEnv, cfg: DQNConfig, *, device) -> None:
        super().__init__(env, cfg, device=device)
        spec = env.action_spec_unbatched.to(self.device)
        n_obs = env.observation_spec["observation"].shape[-1]
        if cfg.afterstate:
            build = getattr(env, "afterstate_q_network", None)
            if build is None:
                raise IncompatibleEnv(
                    f"algo.afterstate=true needs a plant that builds an afterstate network "
                    f"(battery_market does); env {env.name!r} does not: drop algo.afterstate"
                )
            plan = {}
            if cfg.afterstate_plan:
                plan = {"plan": True, "discount": cfg.gamma}
                # passed only when set: a builder without the option need not know it
                if cfg.afterstate_plan_correction:
                    plan["correction"] = True
                if cfg.afterstate_plan_hours:
                    plan["hours"] = cfg.afterstate_plan_hours
            network = build(
                list(cfg.hidden), segments=cfg.afterstate_segments, device=self.device, **plan
            )
        elif cfg.dueling:
            hidden = list(cfg.hidden)
            network = DuelingMlpDQNet(
                env.n_actions,
                mlp_kwargs_feature={
                    "in_features": n_obs,
                    "num_cells": hidden[:-1],
                    "out_features": hidden[-1],
                    "activation_class": torch.nn.ReLU,
                },
                mlp_kwargs_output={"in_features": hidden[-1], "depth": 0},
                device=self.device,
            )
        else:
            network = MLP(
                in_features=n_obs,
                out_features=env.n_actions,
                num_cells=list(cfg.hidden),
                activation_class=torch.nn.ReLU,
                device=self.device,
            )
        if cfg.obs_scale:
            if cfg.afterstate:
                raise IncompatibleEnv(
                    "algo.obs_scale and algo.afterstate=true cannot be combined: the afterstate "
                    "network reads the observation in its physical units; drop algo.obs_scale"
                )
            network = torch.nn.Sequential(
                ObservationScale(cfg.obs_scale, env, self.device), network
            )
        self.eval_policy, self.exploration, self.collection_policy = epsilon_greedy_policies(
            network, in_key="observation", spec=spec, cfg=cfg, device=self.device
        )
        self.loss = DQNLoss(
            self.eval_policy,
            loss_function=cfg.loss_function,
            delay_value=True,
            double_dqn=cfg.double_dqn,
            action_space="categorical",
        )
        self.loss.make_value_estimator(gamma=cfg.gamma)
        #: n-step returns of each collected batch (None: one-step targets).
        self.multi_step = MultiStep(cfg.gamma, cfg.n_steps) if cfg.n_steps > 1 else None
        self._stored_keys = list(self.loss.in_keys)
        if self.multi_step is not None:  # the bootstrap discount is gamma ** steps
            self._stored_keys.append("steps_to_next_obs")
        if cfg.target_update == "soft":
            self.target_updater = SoftUpdate(self.loss, tau=cfg.tau)
        elif cfg.target_update == "hard":
            self.target_updater = HardUpdate(
                self.loss, value_network_update_interval=cfg.target_update_interval
            )
        else:
            raise ValueError(
                f"algo.target_update={cfg.target_update!r} is invalid: choose 'soft' or 'hard'"
            )
        self.optimizer = make_adam(self.loss.parameters(), cfg.lr)
        self.replay_buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(cfg.buffer_size, device=self.device),
            # one draw per collected batch: every gradient step's minibatch (see update)
            batch_size=cfg.updates_per_batch * cfg.batch_size,
        )
        self.gradient_steps = 0
        #: the plan's terminal-value TD (``afterstate_plan_terminal_td``): the network, the pairs
        #: (observation, the observation ``horizon_gap`` hours later) and each env's last steps.
        self.terminal_network = network if cfg.afterstate_plan_terminal_td else None
        self.pair_buffer = None
        self._recent: TensorDictBase | None = None
        if self.terminal_network is not None:
            self.pair_buffer = TensorDictReplayBuffer(
                storage=LazyTensorStorage(cfg.buffer_size, device=self.device),
                batch_size=cfg.updates_per_batch * cfg.batch_size,
            )

    def _remember_pairs(self, batch: TensorDictBase) -> None:
        """Keep (observation, the one ``horizon_gap`` steps later in the same episode) pairs.

        ``batch`` is ``(envs, steps)``; the last ``horizon_gap`` steps of each env wait for the
        next batch, so pairs across batches are kept too.
        """
        gap = self.terminal_network.horizon_gap
        recent = batch.select("observation", ("collector", "traj_ids"))
        if self._recent is not None:
            recent = torch.cat([self._recent, recent], dim=-1)
        if recent.shape[-1] > gap:
            early, late = recent[..., :-gap], recent[..., gap:]
            same = early["collector", "traj_ids"] == late["collector", "traj_ids"]
            pairs = TensorDict(
                {"observation": early["observation"][same], "later": late["observation"][same]},
                batch_size=[int(same.sum())],
                device=self.device,
            )
            if pairs.numel():
                self.pair_buffer.extend(pairs)
        self._recent = recent[..., -gap:].clone()

    def _terminal_td_loss(self, pairs: TensorDictBase) -> torch.Tensor:
        """The terminal value's TD loss on ``pairs``; the target from the target network."""
        network = self.terminal_network
        with (
            torch.no_grad(),
            self.loss.target_value_network_params.to_module(
                self.loss.value_network, preserve_module_state=False
            ),
        ):
            target = network.state_values(pairs["later"])
        return network.terminal_td_loss(pairs["observation"], target)

    def remember(self, batch: TensorDictBase) -> None:
        """Store the batch's transitions, only the entries ``DQNLoss`` reads.

        6 of the collector's 26 entries on the battery: the buffer is 4x smaller and a draw of
        4096 transitions gathers 4x less (1.4 s of 15.6 s training with every entry stored).
        """
        if self.pair_buffer is not None:
            self._remember_pairs(batch)
        if self.multi_step is not None:
            batch = self.multi_step(batch.clone(False))
        self.replay_buffer.extend(batch.reshape(-1).select(*self._stored_keys))

    def update(self, batch: TensorDictBase, frames: int) -> dict[str, float]:
        anneal_epsilon(self.exploration, self.cfg, frames)
        lr = set_learning_rate(
            self.optimizer, self.cfg.lr, self.cfg.lr_end, self.cfg.total_frames, frames
        )
        out = {"epsilon": float(self.exploration.eps), "lr": lr}
        if frames < self.cfg.learning_starts:
            return out
        # One draw for all the gradient steps of this batch: the buffer samples uniformly with
        # replacement and does not change between the steps, so k slices of one draw of
        # k * batch_size are k independent minibatches, for one sampling call instead of k.
        steps, size = self.cfg.updates_per_batch, self.cfg.batch_size
        samples = self.replay_buffer.sample()
        pairs = None
        if self.pair_buffer is not None and len(self.pair_buffer):
            pairs = self.pair_buffer.sample()
        losses, terminal_losses = [], []
        for step in range(steps):
            loss = self.loss(samples[step * size : (step + 1) * size])["loss"]
            losses.append(loss.detach())
            if pairs is not None:
                terminal = self._terminal_td_loss(pairs[step * size : (step + 1) * size])
                terminal_losses.append(terminal.detach())
                loss = loss + terminal
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if self.cfg.max_grad_norm > 0:
                torch.nn.utils.clip_grad_norm_(self.loss.parameters(), self.cfg.max_grad_norm)
            self.optimizer.step()
            self.target_updater.step()
            self.gradient_steps += 1
        out["loss_td"] = float(torch.stack(losses).mean())
        if terminal_losses:
            out["loss_terminal_td"] = float(torch.stack(terminal_losses).mean())
        return out

    def extra_state(self) -> dict[str, Any]:
        state = {"optimizer": self.optimizer.state_dict(), "gradient_steps": self.gradient_steps}
        # HardUpdate counts the gradient steps since the last target copy in a plain attribute
        # that no state_dict holds.
        counter = getattr(self.target_updater, "counter", None)
        if counter is not None:
            state["target_updater_counter"] = int(counter)
        if self.pair_buffer is not None:  # the terminal TD's pairs and the steps waiting for theirs
            state["pair_buffer"] = self.pair_buffer.state_dict()
            if self._recent is not None:
                state["recent"] = {"shape": list(self._recent.shape), **self._recent.to_dict()}
        return state

    def load_extra_state(self, state: dict[str, Any]) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        self.gradient_steps = int(state["gradient_steps"])
        if "target_updater_counter" in state:
            self.target_updater.counter = int(state["target_updater_counter"])
        if self.pair_buffer is not None and "pair_buffer" in state:
            self.pair_buffer.load_state_dict(state["pair_buffer"])
            recent = state.get("recent")
            if recent is not None:
                recent = dict(recent)
                shape = recent.pop("shape")
                self._recent = TensorDict(recent, batch_size=shape, device=self.device)
