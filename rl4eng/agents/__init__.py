"""The learning agents and the registry that names them.

Adding an algorithm: one module here with an :class:`Agent` subclass and its config dataclass,
one line in :data:`AGENTS`, one yaml in ``conf/algo/``. The tests walk this registry.
"""

from __future__ import annotations

from rl4eng.agents.base import Agent, AlgoConfig, IncompatibleEnv
from rl4eng.agents.dqn import DQNAgent, DQNConfig
from rl4eng.agents.ppo import PPOAgent, PPOConfig
from rl4eng.agents.qlearning import QLearningAgent, QLearningConfig

__all__ = ["AGENTS", "Agent", "AlgoConfig", "IncompatibleEnv", "make_agent"]

#: registry: algo name -> (agent class, config dataclass).
AGENTS: dict[str, tuple[type[Agent], type[AlgoConfig]]] = {
    "qlearning": (QLearningAgent, QLearningConfig),
    "dqn": (DQNAgent, DQNConfig),
    "ppo": (PPOAgent, PPOConfig),
}


def make_agent(name: str, env, cfg: AlgoConfig, *, device="cpu") -> Agent:
    """Build the agent registered as ``name`` for ``env`` with its config ``cfg``."""
    try:
        cls, _ = AGENTS[name]
    except KeyError:
        raise ValueError(f"unknown algo {name!r}: choose one of {sorted(AGENTS)}") from None
    return cls(env, cfg, device=device)
