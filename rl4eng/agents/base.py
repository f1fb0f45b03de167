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
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
from torch import nn
from torchrl.modules import EGreedyModule, QValueActor

from rl4eng.errors import ConfigError
from rl4eng.plants.env import EngineeringEnv

__all__ = [
    "Agent",
    "AlgoConfig",
    "IncompatibleEnv",
    "ObservationScale",
    "anneal_epsilon",
    "epsilon_greedy_policies",
    "linear_schedule",
    "make_adam",
    "set_learning_rate",
]


class IncompatibleEnv(ValueError):
    """The algorithm cannot handle this env (its action space or its state)."""


_RANGE_TESTS = {
    "> 0": lambda value: value > 0,
    ">= 0": lambda value: value >= 0,
    "in [0, 1]": lambda value: 0.0 <= value <= 1.0,
}
#: the range of every algorithm setting of that name, in any algorithm's config (checked when the
#: config is built, before any work).
SETTING_RANGES = {
    **dict.fromkeys(("total_frames", "num_envs", "steps_per_batch"), "> 0"),
    **dict.fromkeys(("eval_interval", "max_grad_norm"), ">= 0"),
    **dict.fromkeys(("gamma", "epsilon", "epsilon_end", "gae_lambda", "tau"), "in [0, 1]"),
    **dict.fromkeys(("clip_epsilon", "target_update_interval", "lr", "lr_end"), "> 0"),
    **dict.fromkeys(("alpha", "alpha_end", "batch_size", "buffer_size"), "> 0"),
    **dict.fromkeys(("minibatch_size", "epochs", "updates_per_batch", "n_steps"), "> 0"),
    "afterstate_segments": ">= 0",
    **dict.fromkeys(("initial_action_std", "reward_scale"), "> 0"),
    **dict.fromkeys(
        ("entropy_coeff", "critic_coeff", "learning_starts", "epsilon_decay_frames"), ">= 0"
    ),
}
#: string settings and the values they accept.
SETTING_CHOICES = {"loss_function": ("l2", "l1", "smooth_l1"), "target_update": ("soft", "hard")}


@dataclasses.dataclass
class AlgoConfig:
    """Training budget and loop sizes, shared by every algorithm (fields below each algo's own)."""

    #: registry name of the algorithm.
    name: str = ""
    #: frames (plant-steps) to collect in total.
    total_frames: int = 100_000
    #: plants simulated side by side by the training collector.
    num_envs: int = 64
    #: steps per plant in each collected batch (frames per batch = num_envs * steps_per_batch).
    steps_per_batch: int = 1
    #: discount factor in [0, 1].
    gamma: float = 0.99
    #: frames between two periodic evaluations (0: only at the end).
    eval_interval: int = 10_000
    #: gradient-norm clipping (0 disables it; unused by tabular agents).
    max_grad_norm: float = 0.0

    def __post_init__(self) -> None:
        """Refuse a setting out of its range (:data:`SETTING_RANGES`, :data:`SETTING_CHOICES`)."""
        for setting in dataclasses.fields(self):
            key, value = setting.name, getattr(self, setting.name)
            if key in SETTING_RANGES:
                rule = SETTING_RANGES[key]
                if not _RANGE_TESTS[rule](value):
                    raise ConfigError(f"algo.{key}={value} is invalid: it must be {rule}")
            elif key in SETTING_CHOICES and value not in SETTING_CHOICES[key]:
                raise ConfigError(
                    f"algo.{key}={value!r} is invalid: it must be one of "
                    f"{', '.join(SETTING_CHOICES[key])}"
                )
            elif key == "hidden" and not all(size > 0 for size in value):
                raise ConfigError(
                    f"algo.hidden={list(value)} is invalid: it must be a list of layer sizes > 0"
                )
            elif key == "obs_scale" and not all(factor != 0 for factor in value):
                # A zero factor hides its feature from the network.
                raise ConfigError(
                    f"algo.obs_scale={list(value)} is invalid: every factor must be other than 0 "
                    "(or algo.obs_scale=[] for no scaling)"
                )

    @property
    def frames_per_batch(self) -> int:
        """Frames in one collected batch."""
        return self.num_envs * self.steps_per_batch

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


class ObservationScale(nn.Module):
    """Multiply the observation by a fixed per-feature scale (``algo.obs_scale``) before a network.

    Args:
        scale: one factor per observation feature (empty: 1, no scaling).
        env: the env observed; a scale of another length is a :class:`ConfigError`.
        device: where the scale lives.
    """

    def __init__(self, scale: list[float], env: EngineeringEnv, device) -> None:
        super().__init__()
        n_obs = env.observation_spec["observation"].shape[-1]
        if scale and len(scale) != n_obs:
            raise ConfigError(
                f"algo.obs_scale has {len(scale)} entries but env={env.name} observes {n_obs}: "
                f"give {n_obs} factors, one per observation feature, or algo.obs_scale=[] for none"
            )
        self.register_buffer("scale", torch.tensor(list(scale) or [1.0], device=device))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale


def make_adam(parameters, lr: float) -> torch.optim.Adam:
    """Adam with PyTorch's fused kernel (one kernel over all parameters, CPU and CUDA).

    Measured on this 2-core CPU with the DQN's 128x128 network: 109 us per step fused, 279 us
    with the default for-loop implementation (the same update up to floating point rounding).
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


class Agent(nn.Module):
    """Base class of the learning agents (see the module docstring for the contract)."""

    #: registry name (the ``algo`` choice and the policy's name in ``results.json``).
    name: ClassVar[str] = ""
    #: True: ``update`` learns from the fresh batch; False: from the replay buffer.
    on_policy: ClassVar[bool] = True
    #: the agent needs discrete actions (an env with an ``action_mode`` is switched to discrete).
    needs_discrete_actions: ClassVar[bool] = False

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
        self.cfg = cfg
        self.device = torch.device(device)

    @classmethod
    def check_env(cls, env: EngineeringEnv) -> None:
        """Raise :class:`IncompatibleEnv` if the agent cannot learn on ``env``."""
        if cls.needs_discrete_actions and not env.discrete_actions:
            raise IncompatibleEnv(
                f"{cls.name} needs discrete actions but env {env.name!r} has continuous ones: "
                "use env.action_mode=discrete or algo=ppo"
            )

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
