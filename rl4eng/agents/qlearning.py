"""Tabular Q-learning, the chapter's algorithm, run on many plants at once.

The chapter's rule, ``Q(s, a) += alpha * (r + gamma * max_a' Q(s', a') - Q(s, a))``, with
epsilon-greedy exploration. Batched: every plant of the batch makes one transition per step and
the table receives one update per step. When several plants hit the same ``(s, a)`` in the same
step, their TD targets are *averaged* and applied once (a scatter-mean); applying them one after
the other would weight the visit order, and a plain ``index_put`` would silently keep only one.

The table is a TorchRL ``QValueActor`` over a lookup module, the exploration TorchRL's
``EGreedyModule``, so the policies have exactly the interface of DQN's. Exploration and learning
rate follow linear schedules over frames (set ``*_end`` equal to the start for constants).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn

from rl4eng.agents.base import (
    Agent,
    AlgoConfig,
    IncompatibleEnv,
    anneal_epsilon,
    epsilon_greedy_policies,
    linear_schedule,
    setting,
)
from rl4eng.plants.env import EngineeringEnv

__all__ = ["QLearningAgent", "QLearningConfig"]


@dataclasses.dataclass
class QLearningConfig(AlgoConfig):
    """Tabular Q-learning (defaults: the chapter's tank settings, many plants)."""

    name: str = "qlearning"
    #: learning rate at the start of training.
    alpha: float = setting(0.2, range="> 0")
    #: learning rate at the end of ``alpha_decay_frames`` (then constant).
    alpha_end: float = setting(0.2, range="> 0")
    #: frames over which alpha decays linearly (0: constant alpha).
    alpha_decay_frames: int = 0
    #: exploration rate at the start.
    epsilon: float = setting(0.2, range="in [0, 1]")
    #: exploration rate after ``epsilon_decay_frames``.
    epsilon_end: float = setting(0.2, range="in [0, 1]")
    #: frames over which epsilon decays linearly.
    epsilon_decay_frames: int = setting(1, range=">= 0")
    #: initial value of every table entry.
    initial_value: float = 0.0


class QTable(nn.Module):
    """A table of action values indexed by the env's discrete ``state``."""

    def __init__(self, n_states: int, n_actions: int, initial_value: float, device) -> None:
        super().__init__()
        self.register_buffer(
            "values", torch.full((n_states, n_actions), float(initial_value), device=device)
        )

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.values[state]


class StackedQTable(nn.Module):
    """The tables of ``n`` independent copies, ``(n, states, actions)``: copy ``i`` reads its
    table at the states ``[i]`` of an input of leading size ``n`` (or at the ``i``-th ``k`` of a
    flat one of leading size ``n * k``, one env's plants copy-major)."""

    def __init__(self, values: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("values", values)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        n = self.values.shape[0]
        flat = state.shape[0] != n
        if flat:
            state = state.unflatten(0, (n, -1))
        copy = torch.arange(n, device=state.device).view(n, *([1] * (state.dim() - 1)))
        values = self.values[copy, state]
        return values.flatten(0, 1) if flat else values


class QLearningAgent(Agent):
    """Batched tabular Q-learning (see the module docstring)."""

    name = "qlearning"
    on_policy = True  # learns online from each fresh transition, as in the chapter
    supports_continuous_actions = False

    def __init__(
        self,
        env: EngineeringEnv,
        cfg: QLearningConfig,
        *,
        device,
        table: nn.Module | None = None,
    ) -> None:
        """``table``: a :class:`StackedQTable` (see :meth:`stack`; by default the agent's own)."""
        super().__init__(env, cfg, device=device)
        cfg = self.cfg
        self.table = table or QTable(env.n_states, env.n_actions, cfg.initial_value, self.device)
        #: 0: one agent; n: a stack of n independent copies (:meth:`stack`).
        self.copies = table.values.shape[0] if table is not None else 0
        spec = env.action_spec_unbatched.to(self.device)
        self.eval_policy, self.exploration, self.collection_policy = epsilon_greedy_policies(
            self.table, in_key="state", spec=spec, cfg=cfg, device=self.device
        )
        self.alpha = cfg.alpha

    @classmethod
    def check_env(cls, env: EngineeringEnv) -> None:
        super().check_env(env)
        if "state" not in env.observation_spec:
            raise IncompatibleEnv(
                f"qlearning needs a discrete 'state' but env {env.name!r} has none"
            )

    @classmethod
    def stacks(cls, cfg: QLearningConfig) -> bool:
        """Every config stacks: the copies' tables side by side."""
        return True

    @classmethod
    def stack(cls, agents: list[QLearningAgent], env: EngineeringEnv) -> QLearningAgent:
        """One agent updating ``agents``' tables side by side (``env``: one copy's training env;
        the stack's batches are ``(len(agents), plants, steps)``)."""
        first = agents[0]
        table = StackedQTable(torch.stack([a.table.values for a in agents]).clone())
        stacked = cls(env, first.cfg, device=first.device, table=table)
        stacked.alpha = first.alpha
        stacked.exploration.eps.copy_(first.exploration.eps)  # a resumed schedule's rate
        return stacked

    def unstack(self, agents: list[QLearningAgent]) -> None:
        """Write each copy's table, learning rate and exploration rate into ``agents``."""
        for i, agent in enumerate(agents):
            agent.table.values.copy_(self.table.values[i])
            agent.alpha = self.alpha
            agent.exploration.eps.copy_(self.exploration.eps)

    @torch.no_grad()
    def update(self, batch: TensorDictBase, frames: int) -> dict[str, float]:
        cfg = self.cfg
        self.alpha = linear_schedule(cfg.alpha, cfg.alpha_end, cfg.alpha_decay_frames, frames)
        values = self.table.values
        n_actions = values.shape[-1]
        copies = max(self.copies, 1)
        # A stack's entries of copy i come after copy i - 1's, in one flat index.
        per_copy = values[0].numel() if self.copies else 0
        offset = torch.arange(copies, device=values.device).repeat_interleave(
            batch[..., 0].numel() // copies
        )
        flat = values.view(-1)
        td_errors = []
        # Time steps in order: the chapter's online rule, one table update per environment step.
        for t in range(batch.shape[-1]):
            step = batch[..., t]
            state, action = step["state"], step["action"]
            bootstrap = self.table(step["next", "state"]).amax(-1).reshape(-1)
            state, action = state.reshape(-1), action.reshape(-1)
            reward = step["next", "reward"].reshape(-1)
            terminal = step["next", "terminated"].reshape(-1)
            target = reward + cfg.gamma * bootstrap * (~terminal)
            index = state * n_actions + action + offset * per_copy
            # Scatter-mean of the targets of plants that share (s, a) this step.
            total = torch.zeros_like(flat).index_add_(0, index, target)
            count = torch.zeros_like(flat).index_add_(0, index, torch.ones_like(target))
            visited = count > 0
            mean_target = total[visited] / count[visited]
            if self.copies:  # each copy's mean over the entries it visited
                error = torch.zeros_like(flat)
                error[visited] = (mean_target - flat[visited]).abs()
                seen = visited.view(copies, -1).sum(1)
                td_errors.append(error.view(copies, -1).sum(1) / seen.clamp(min=1))
            else:
                td_errors.append((mean_target - flat[visited]).abs().mean())
            flat[visited] += self.alpha * (mean_target - flat[visited])
        # Anneal epsilon by the frames just collected.
        anneal_epsilon(self.exploration, self.cfg, frames)
        out = {"alpha": self.alpha, "epsilon": float(self.exploration.eps)}
        if self.copies:
            errors = torch.stack(td_errors).mean(0).tolist()
            return {"td_error": errors} | {k: [v] * copies for k, v in out.items()}
        return {"td_error": float(torch.stack(td_errors).mean())} | out

    def extra_state(self) -> dict[str, Any]:
        return {"alpha": self.alpha}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        self.alpha = float(state["alpha"])
