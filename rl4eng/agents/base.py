"""What an agent supplies to the shared trainer.

An :class:`Agent` owns its networks (or table), its TorchRL loss and optimiser, and, if it learns
off-policy, its replay buffer. It hands the trainer two policies and one update:

``collection_policy``
    the exploring policy the collector runs (epsilon-greedy, or sampling from the distribution).
``eval_policy``
    the greedy/deterministic policy the evaluation harness runs, exactly like a baseline.
``update(batch, frames)``
    learn from the batch just collected (``on_policy``: PPO, and tabular Q-learning, which learns
    online from each transition as in the chapter) or, for off-policy agents, from the replay
    buffer the trainer has just extended with that batch through ``remember(batch)`` (DQN).

Everything that carries learning state is in ``state_dict()`` (weights or table, optimiser,
target network, exploration schedule, buffer), so a checkpoint restores the agent exactly.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
from torch import nn
from torchrl.modules import EGreedyModule, QValueActor

from rl4eng.errors import ConfigError
from rl4eng.models.mlp import ObservationScale
from rl4eng.plants.env import EngineeringEnv

__all__ = [
    "AGENTS",
    "Agent",
    "AlgoConfig",
    "IncompatibleEnv",
    "ObservationScale",
    "action_space_error",
    "anneal_epsilon",
    "end_at_horizon",
    "epsilon_greedy_policies",
    "horizon_terminal",
    "linear_schedule",
    "make_adam",
    "set_learning_rate",
    "setting",
]


#: the most steps per plant in one batch when ``steps_per_batch`` is derived from the episode.
MAX_STEPS_PER_BATCH = 256


class IncompatibleEnv(ValueError):
    """The algorithm cannot handle this env (its action space or its state)."""


#: the ranges a setting may declare, and the test of each.
_RANGE_TESTS = {
    "> 0": lambda value: value > 0,
    ">= 0": lambda value: value >= 0,
    "in [0, 1]": lambda value: 0.0 <= value <= 1.0,
    "each > 0": lambda value: all(size > 0 for size in value),
}


def setting(
    default: Any = dataclasses.MISSING,
    *,
    default_factory: Any = dataclasses.MISSING,
    range: str | None = None,
    choices: tuple[str, ...] | None = None,
) -> Any:
    """A config field with its range or its choices declared on it, checked when built.

    ``lr: float = setting(3e-4, range="> 0")``; ``loss_function: str = setting("l2",
    choices=("l2", "l1"))``. The ranges: ``"> 0"``, ``">= 0"``, ``"in [0, 1]"``, and
    ``"each > 0"`` (a list of layer sizes). :class:`AlgoConfig` checks every field so declared,
    in any subclass, before any work (``algo.lr=0 is invalid: it must be > 0``).
    """
    if range is not None and range not in _RANGE_TESTS:
        raise ValueError(f"range={range!r} is not one of {', '.join(_RANGE_TESTS)}")
    metadata: dict[str, Any] = {}
    if range is not None:
        metadata["range"] = range
    if choices is not None:
        metadata["choices"] = tuple(choices)
    return dataclasses.field(default=default, default_factory=default_factory, metadata=metadata)


@dataclasses.dataclass
class AlgoConfig:
    """Training budget and loop sizes, shared by every algorithm (fields below each algo's own)."""

    #: registry name of the algorithm.
    name: str = ""
    #: frames (plant-steps) to collect in total.
    total_frames: int = setting(100_000, range="> 0")
    #: plants simulated side by side by the training collector.
    num_envs: int = setting(64, range="> 0")
    #: steps per plant in each collected batch (frames per batch = num_envs * steps_per_batch).
    steps_per_batch: int = setting(1, range="> 0")
    #: discount factor in [0, 1].
    gamma: float = setting(0.99, range="in [0, 1]")
    #: frames between two periodic evaluations (0: only at the end).
    eval_interval: int = setting(10_000, range=">= 0")
    #: gradient-norm clipping (0 disables it; unused by tabular agents).
    max_grad_norm: float = setting(0.0, range=">= 0")
    #: judge the policy of the periodic evaluation that scored best on the validation starts
    #: (the latest of equals), not the last one: it is loaded back at the end of training, and
    #: the final evaluation and checkpoint are of it. ``None``: the plant's
    #: :attr:`~rl4eng.plants.plant.Plant.keep_best` (a declared plant: yes; the shipped: no).
    keep_best: bool | None = None

    def __post_init__(self) -> None:
        """Refuse a setting out of the range or choices its field declares (:func:`setting`)."""
        for field in dataclasses.fields(self):
            key, value = field.name, getattr(self, field.name)
            if value is None:  # derived from the plant (:meth:`resolved`)
                continue
            rule, choices = field.metadata.get("range"), field.metadata.get("choices")
            if rule == "each > 0" and not _RANGE_TESTS[rule](value):
                raise ConfigError(
                    f"algo.{key}={list(value)} is invalid: it must be a list of layer sizes > 0"
                )
            if rule is not None and not _RANGE_TESTS[rule](value):
                raise ConfigError(f"algo.{key}={value} is invalid: it must be {rule}")
            if choices is not None and value not in choices:
                raise ConfigError(
                    f"algo.{key}={value!r} is invalid: it must be one of {', '.join(choices)}"
                )
            elif key == "obs_scale" and not all(factor != 0 for factor in value):
                # A zero factor hides its feature from the network.
                raise ConfigError(
                    f"algo.obs_scale={list(value)} is invalid: every factor must be other than 0 "
                    "(or algo.obs_scale=[] for no scaling)"
                )

    @property
    def frames_per_batch(self) -> int:
        """Frames in one collected batch (of a config :meth:`resolved` for its plant)."""
        return self.num_envs * self.steps_per_batch

    def resolved(self, env: EngineeringEnv) -> AlgoConfig:
        """This config with every setting left ``None`` derived from the plant ``env``.

        The base derives the batch shape: ``steps_per_batch`` whole episodes
        (``env.max_steps``, at most :data:`MAX_STEPS_PER_BATCH`) and ``num_envs`` plants so that a
        batch holds about :attr:`target_batch_frames` frames (a power of two, 8 to 1024).
        ``eval_interval`` (where ``None``) is an eighth of ``total_frames``, at least one batch.
        Subclasses derive their own settings on top.
        """
        changes: dict[str, Any] = {}
        steps = self.steps_per_batch
        if steps is None:
            steps = changes["steps_per_batch"] = min(int(env.max_steps), MAX_STEPS_PER_BATCH)
        if self.num_envs is None:
            wanted = max(1.0, self.target_batch_frames / steps)
            changes["num_envs"] = int(min(1024, max(8, 2 ** round(math.log2(wanted)))))
        if self.eval_interval is None:  # an eighth of the budget, at least one batch
            envs = changes.get("num_envs", self.num_envs)
            changes["eval_interval"] = max(envs * steps, self.total_frames // 8)
        if self.keep_best is None:
            changes["keep_best"] = _plant_flag(env, "keep_best")
        return dataclasses.replace(self, **changes) if changes else self

    #: frames per collected batch that :meth:`resolved` aims at when it derives the batch shape.
    target_batch_frames: ClassVar[int] = 16_384

    def check_together(self, given: frozenset[str] = frozenset()) -> None:
        """Refuse settings that contradict each other (``batch_size`` above ``buffer_size``).

        Each field's own range is checked by ``__post_init__``; pairs are checked here, by the
        commands' config check (:func:`rl4eng.config.validate_config`), so that code may build
        a config one field at a time (``DQNConfig(buffer_size=100)`` for a small test agent).

        Args:
            given: the settings the command line sets (``algo.`` dropped).

        Raises:
            ConfigError: the one line naming both settings and the fix.
        """


def horizon_terminal(env: EngineeringEnv) -> bool:
    """``algo.horizon_terminal=None`` on ``env``: the plant's
    :attr:`~rl4eng.plants.plant.Plant.finite_horizon` (``False`` for a plant not registered)."""
    return _plant_flag(env, "finite_horizon")


def _plant_flag(env: EngineeringEnv, flag: str) -> bool:
    """The plant's class attribute ``flag`` (``False`` for a plant not registered)."""
    from rl4eng.plants.registry import PLANTS

    plant = PLANTS.get(env.name)
    return bool(plant is not None and getattr(plant, flag))


def end_at_horizon(batch: TensorDictBase) -> TensorDictBase:
    """``batch`` (in place) with every episode cut at the time limit marked ``terminated``.

    The agents' value targets then take nothing beyond a plant's last step: its objective
    ends there (``algo.horizon_terminal``). ``done`` and ``truncated`` stay as collected.
    """
    terminated, truncated = batch.get(("next", "terminated")), batch.get(("next", "truncated"))
    batch.set(("next", "terminated"), terminated | truncated)
    return batch


def linear_schedule(start: float, end: float, duration: int, frames: int) -> float:
    """Linear interpolation from ``start`` to ``end`` over ``duration`` frames, then constant."""
    if duration <= 0:
        return end
    frac = min(max(frames / duration, 0.0), 1.0)
    return start + frac * (end - start)


def epsilon_greedy_policies(module: nn.Module, *, in_key: str, spec, cfg, device):
    """The greedy and the exploring policy of a value-based agent, from TorchRL's modules.

    Args:
        module: maps ``in_key`` to one value per discrete action (a network or a table).
        in_key: the tensordict entry the values are computed from.
        spec: the env's unbatched action spec.
        cfg: a config with ``epsilon``, ``epsilon_end`` and ``epsilon_decay_frames``.
        device: where the modules live.

    Returns:
        ``(greedy, exploration, exploring)``: a ``QValueActor`` (the evaluation policy), the
        annealed ``EGreedyModule`` (its ``step(frames)`` anneals epsilon), and the two in sequence
        (the collection policy).
    """
    greedy = QValueActor(module, in_keys=[in_key], spec=spec, action_space="categorical")
    exploration = EGreedyModule(
        spec,
        eps_init=cfg.epsilon,
        eps_end=cfg.epsilon_end,
        annealing_num_steps=max(1, cfg.epsilon_decay_frames),
        device=device,
    )
    return greedy, exploration, TensorDictSequential(greedy, exploration)


def anneal_epsilon(exploration: EGreedyModule, cfg, frames: int) -> float:
    """Set the exploration rate of ``exploration`` for ``frames`` frames done; return it.

    The linear schedule of ``EGreedyModule.step``, computed in one go: ``step(n)`` loops once per
    frame (13 us each), which was 80% of tabular Q-learning's training time.
    """
    eps = linear_schedule(cfg.epsilon, cfg.epsilon_end, cfg.epsilon_decay_frames, frames)
    exploration.eps.fill_(eps)
    return eps


def action_space_error(agent_cls: type[Agent], env_cls: type, discrete: bool) -> str:
    """The one line for ``agent_cls`` on a plant of ``env_cls`` whose actions it cannot take.

    It names a fix the plant has: ``env.action_mode=...`` only where the env's constructor takes
    an ``action_mode`` (and the agent supports the other mode), and the algorithms that fit.
    """
    import inspect

    have, want = ("discrete", "continuous") if discrete else ("continuous", "discrete")
    name = getattr(env_cls, "name", env_cls.__name__)
    fixes = []
    if "action_mode" in inspect.signature(env_cls.__init__).parameters and agent_cls.supports(
        discrete=not discrete
    ):
        fixes.append(f"env.action_mode={want}")
    fit = sorted(a for a, (cls, _) in AGENTS.items() if cls.supports(discrete=discrete))
    if fit:
        fixes.append(f"an algorithm for {have} actions: algo={' or algo='.join(fit)}")
    return f"{agent_cls.name} needs {want} actions but env {name!r} has {have} ones" + (
        f": use {', or '.join(fixes)}" if fixes else ""
    )


def make_adam(parameters, lr: float) -> torch.optim.Adam:
    """Adam with PyTorch's fused kernel (one kernel over all parameters, CPU and CUDA).

    The same update as the default for-loop implementation, in less time per step (measured in
    docs/experiments/2026-12-performance.md, "Fused Adam").
    """
    return torch.optim.Adam(parameters, lr=lr, fused=True)


def set_learning_rate(
    optimizer: torch.optim.Optimizer, start: float, end: float, duration: int, frames: int
) -> float:
    """Set the optimiser's learning rate on a linear schedule over frames; return it."""
    lr = linear_schedule(start, end, duration, frames)
    for group in optimizer.param_groups:
        group["lr"] = lr
    return lr


#: registry: algo name -> (agent class, config dataclass); filled by ``rl4eng.agents`` (the
#: built-in algorithms and :func:`rl4eng.agents.register_agent`). Here, beside :class:`Agent`,
#: so that an agent's checks can name the algorithms that fit a plant.
AGENTS: dict[str, tuple[type[Agent], type[AlgoConfig]]] = {}


class Agent(nn.Module):
    """Base class of the learning agents (see the module docstring for the contract)."""

    #: registry name (the ``algo`` choice and the policy's name in ``results.json``).
    name: ClassVar[str] = ""
    #: True: ``update`` learns from the fresh batch; False: from the replay buffer.
    on_policy: ClassVar[bool] = True
    #: the action spaces the agent learns on. Everything that pairs plants with algorithms (the
    #: tests, the benchmarks, ``--help``) reads these; an env with an ``action_mode`` is switched
    #: to the mode the agent supports.
    supports_discrete_actions: ClassVar[bool] = True
    supports_continuous_actions: ClassVar[bool] = True

    #: what the trainer may use, and all it may use: the exploring policy the collector runs,
    #: the deterministic policy the evaluation runs, the replay buffer of an off-policy agent
    #: (filled by ``remember``; checkpointed by the loop) and the optimiser whose steps the loop
    #: guards against non-finite gradients (``None``: a tabular agent).
    collection_policy: nn.Module
    eval_policy: nn.Module
    replay_buffer: Any = None
    optimizer: torch.optim.Optimizer | None = None

    def __init__(self, env: EngineeringEnv, cfg: AlgoConfig, *, device: torch.device) -> None:
        super().__init__()
        self.check_env(env)
        #: the settings, with those left to the plant derived from ``env`` (:meth:`AlgoConfig.resolved`).
        self.cfg = cfg.resolved(env)
        self.device = torch.device(device)

    @classmethod
    def supports(cls, *, discrete: bool) -> bool:
        """True when the agent learns on discrete (``discrete=True``) or continuous actions."""
        return cls.supports_discrete_actions if discrete else cls.supports_continuous_actions

    @classmethod
    def check_env(cls, env: EngineeringEnv) -> None:
        """Raise :class:`IncompatibleEnv` if the agent cannot learn on ``env``."""
        if not cls.supports(discrete=env.discrete_actions):
            raise IncompatibleEnv(action_space_error(cls, type(env), env.discrete_actions))

    @classmethod
    def stacks(cls, cfg: AlgoConfig) -> bool:
        """Whether agents of ``cfg`` train several seeds as one stack (``seeds=[...]``: a
        ``stack(agents, env)`` constructor and an ``unstack(agents)``; see
        :mod:`rl4eng.run.stacked`). By default not: the seeds train one after another."""
        return False

    def remember(self, batch: TensorDictBase) -> None:
        """Off-policy agents: add the collected ``batch`` to the replay buffer (before ``update``)."""
        self.replay_buffer.extend(batch.reshape(-1))

    def update(self, batch: TensorDictBase, frames: int) -> dict[str, float]:
        """Learn from ``batch`` (shape ``(num_envs, steps)``); ``frames`` counts frames so far."""
        raise NotImplementedError

    def extra_state(self) -> dict[str, Any]:
        """Non-module state to checkpoint (counters, schedules); restored by ``load_extra_state``."""
        return {}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`extra_state` returned."""
