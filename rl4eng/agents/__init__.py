"""The learning agents and the registry that names them.

Adding an algorithm: one module with an :class:`Agent` subclass (declaring the action spaces it
supports: ``supports_discrete_actions`` / ``supports_continuous_actions``) and its config
dataclass, and one call, ``register_agent(MyAgent, MyConfig)``; ``algo=<name>`` then works on
every command (its config is the dataclass's defaults unless ``conf/algo/<name>.yaml`` exists).
The tests, the benchmarks and ``--help`` walk this registry and pair an algorithm only with the
plants whose actions it supports.
"""

from __future__ import annotations

from rl4eng.agents.base import AGENTS, Agent, AlgoConfig, IncompatibleEnv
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
    "env_config_for",
    "make_agent",
    "register_agent",
    "action_modes",
    "fits",
]

#: registry: algo name -> (agent class, config dataclass) (the dict lives in agents/base.py).
AGENTS.update(
    {
        "qlearning": (QLearningAgent, QLearningConfig),
        "dqn": (DQNAgent, DQNConfig),
        "ppo": (PPOAgent, PPOConfig),
    }
)


def register_agent(agent_cls: type[Agent], config_cls: type[AlgoConfig]) -> type[Agent]:
    """Make ``agent_cls`` (with its config dataclass) the algorithm ``algo=<agent_cls.name>``.

    Raises:
        ValueError: no name, a config that is no :class:`AlgoConfig` or names another algorithm,
            no action space supported, or another algorithm has the name.
    """
    import dataclasses

    name = agent_cls.name
    if not name or not (isinstance(agent_cls, type) and issubclass(agent_cls, Agent)):
        raise ValueError(f"{agent_cls!r} cannot be registered: give an Agent subclass a `name`")
    if not (dataclasses.is_dataclass(config_cls) and issubclass(config_cls, AlgoConfig)):
        raise ValueError(f"algo {name!r}: its config must be an AlgoConfig dataclass")
    if config_cls().name != name:
        raise ValueError(
            f"algo {name!r}: its config's `name` default is {config_cls().name!r}: set it to "
            f"{name!r}"
        )
    if not (agent_cls.supports_discrete_actions or agent_cls.supports_continuous_actions):
        raise ValueError(f"algo {name!r} supports neither discrete nor continuous actions")
    known = AGENTS.get(name)
    if known is not None and known[0] is not agent_cls:
        raise ValueError(
            f"an algorithm named {name!r} is registered already ({known[0].__name__}): choose "
            "another name"
        )
    AGENTS[name] = (agent_cls, config_cls)
    return agent_cls


def action_modes(plant: str) -> tuple[bool, ...]:
    """The action spaces plant ``plant`` offers: ``(discrete,)`` flags of its default env, and
    the other one where its env takes an ``action_mode``."""
    import inspect

    from rl4eng.plants import get_plant, make_env

    env_cls = get_plant(plant).env_cls
    if "action_mode" in inspect.signature(env_cls.__init__).parameters:
        return (True, False)
    return (make_env(plant, batch_size=1).discrete_actions,)


def fits(algo: str, plant: str) -> bool:
    """True when algorithm ``algo`` can train on plant ``plant`` (in one of its action modes)."""
    return any(AGENTS[algo][0].supports(discrete=d) for d in action_modes(plant))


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


def env_config_for(cfg):
    """The env config the algorithm of ``cfg`` trains on (discrete actions for DQN/Q-learning).

    An algorithm that needs discrete actions on a plant with an ``action_mode`` gets the discrete
    mode automatically (the run prints the switch and saves it with its config). If the user
    asked for the other mode explicitly, that cannot work, and is an error.
    """
    from rl4eng.errors import ConfigError
    from rl4eng.overrides import override_key, task_overrides

    agent_cls, _ = AGENTS[cfg.algo.name]
    env_cfg = cfg.env
    mode = env_cfg.get("action_mode")
    if mode not in ("continuous", "discrete") or agent_cls.supports(discrete=mode == "discrete"):
        return env_cfg
    other = "discrete" if mode == "continuous" else "continuous"
    if any(override_key(o) == "env.action_mode" for o in task_overrides()):
        fit = sorted(a for a, (c, _) in AGENTS.items() if c.supports(discrete=mode == "discrete"))
        raise ConfigError(
            f"algo={cfg.algo.name} needs {other} actions but env.action_mode={mode} was "
            f"asked for: use env.action_mode={other} or algo={' or algo='.join(fit)}"
        )
    env_cfg = env_cfg.copy()
    env_cfg.action_mode = other
    return env_cfg
