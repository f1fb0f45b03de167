"""The learning agents and the registry that names them.

Adding an algorithm: one module here with an :class:`Agent` subclass and its config dataclass,
one line in :data:`AGENTS`, one yaml in ``conf/algo/``. The tests walk this registry.
"""

from __future__ import annotations

from rl4eng.agents.base import Agent, AlgoConfig, IncompatibleEnv
from rl4eng.agents.dqn import DQNAgent, DQNConfig
from rl4eng.agents.ppo import PPOAgent, PPOConfig
from rl4eng.agents.qlearning import QLearningAgent, QLearningConfig

__all__ = [
    "AGENTS",
    "Agent",
    "AlgoConfig",
    "IncompatibleEnv",
    "algo_config",
    "build_agent",
    "make_agent",
]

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
    return cls(env, cfg.resolved(env), device=device)


def algo_config(cfg) -> AlgoConfig:
    """The ``algo`` node of a run config as its dataclass (a config read back is plain data)."""
    from omegaconf import OmegaConf

    schema = OmegaConf.structured(AGENTS[cfg.algo.name][1])
    return OmegaConf.to_object(OmegaConf.merge(schema, cfg.algo))


def build_agent(cfg, env_cfg, *, device="cpu"):
    """The agent of run config ``cfg`` and its batched training env (seeded from ``cfg.seed``).

    Args:
        cfg: a composed run config (``algo``, ``seed``).
        env_cfg: the env config the agent trains on.
        device: where the agent and the env live.

    Returns:
        ``(agent, train_env)``.

    Raises:
        ConfigError: the algorithm cannot handle the env, or a parameter is bad.
    """
    from rl4eng.errors import ConfigError
    from rl4eng.plants import build_env
    from rl4eng.seeding import derive_seed

    # Settings left to the plant (the batch shape, ...) are derived from a one-plant probe of it.
    settings = algo_config(cfg).resolved(build_env(env_cfg, batch_size=1, seed=0, device=device))
    train_env = build_env(
        env_cfg, batch_size=settings.num_envs, seed=derive_seed(cfg.seed, "train"), device=device
    )
    try:
        agent = make_agent(cfg.algo.name, train_env, settings, device=device)
    except IncompatibleEnv as exc:
        raise ConfigError(str(exc)) from None
    return agent, train_env
