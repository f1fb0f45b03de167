"""Typed Hydra configs: every config group is backed by a dataclass in the ``ConfigStore``.

A misspelled key, a wrong type or an unknown choice stops a run before any work, with a one-line
message (see :func:`rl4eng.cli.run_hydra`).

Each value lives in one place:

* **env** parameters: the keyword arguments of the env class (``TankLevelEnv.__init__`` ...),
  declared in its parameter table (``TankLevelEnv.parameters``: type and default from the
  signature, doc and range). The schema of ``conf/env/<name>.yaml`` is *generated* from that
  table (or, for an env without one, the signature), so a default is never written twice; the
  yaml only names the env and what it changes.
* everything else: the dataclasses below (and the algorithm dataclasses registered by
  ``rl4eng.agents``).
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import types
import typing
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, OmegaConf

from rl4eng.errors import ConfigError
from rl4eng.plants import PLANTS, EngineeringEnv
from rl4eng.plants.params import RUNTIME_ARGS
from rl4eng.seeding import EVAL_SEED

__all__ = [
    "EVAL_SEED",
    "ConditionsConfig",
    "EvalConfig",
    "EvaluateConfig",
    "LoggerConfig",
    "TrainConfig",
    "check_device",
    "check_range",
    "env_schema",
    "register_configs",
    "validate_config",
]


def _omegaconf_type(annotation: Any) -> Any:
    """Map a constructor annotation to a type OmegaConf can validate."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        return Optional[_omegaconf_type(inner[0])]  # noqa: UP045 (OmegaConf needs typing.Optional)
    if origin is typing.Literal:
        return str
    if origin in (Sequence, list, tuple) or (
        isinstance(origin, type) and issubclass(origin, Sequence) and origin is not str
    ):
        if args and typing.get_origin(args[0]) in (Sequence, list, tuple):
            return list[Any]  # OmegaConf 2.3 refuses an int in a list[list[float]]: checked later
        return list[_omegaconf_type(args[0])] if args else list[Any]
    return annotation


def check_range(ok: bool, key: str, value: Any, rule: str) -> None:
    """Raise the one-line :class:`ConfigError` of a setting out of its range unless ``ok``."""
    if not ok:
        raise ConfigError(f"{key}={value} is invalid: it must be {rule}")


def check_device(device: str) -> None:
    """Raise :class:`ConfigError` unless ``device`` is cpu or a CUDA device that is visible."""
    if device not in ("cpu", "cuda") and not str(device).startswith("cuda:"):
        raise ConfigError(f"device={device!r} is invalid: choose cpu or cuda")
    if str(device).startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise ConfigError(
                f"device={device} was asked for but no CUDA device is visible: use device=cpu"
            )


def _env_fields(env_cls: type[EngineeringEnv]) -> list[tuple[str, Any, Any]]:
    """``(name, annotation, default)`` of each physical parameter of ``env_cls``: its parameter
    table (:attr:`~rl4eng.plants.env.EngineeringEnv.parameters`), or, for an env without one,
    its ``__init__`` signature."""
    if getattr(env_cls, "parameters", None):
        return [
            (name, param.annotation or param.type, param.default)
            for name, param in env_cls.parameters.items()
        ]
    hints = typing.get_type_hints(env_cls.__init__)
    return [
        (pname, hints.get(pname, Any), param.default)
        for pname, param in inspect.signature(env_cls.__init__).parameters.items()
        if pname != "self" and param.kind is not param.VAR_KEYWORD and pname not in RUNTIME_ARGS
    ]


def env_schema(env_cls: type[EngineeringEnv]) -> type:
    """A dataclass whose fields are the physical parameters of ``env_cls`` plus ``name``."""
    fields: list[tuple[str, Any, Any]] = [("name", str, dataclasses.field(default=env_cls.name))]
    for pname, annotation, default in _env_fields(env_cls):
        ftype = _omegaconf_type(annotation)
        if isinstance(default, (list, tuple)):
            value = [list(v) if isinstance(v, (list, tuple)) else v for v in default]
            spec = dataclasses.field(default_factory=lambda value=value: list(value))
        else:
            spec = dataclasses.field(default=default)
        fields.append((pname, ftype, spec))
    return dataclasses.make_dataclass(f"{env_cls.__name__}Config", fields)


@dataclasses.dataclass
class EvalConfig:
    """The standard evaluation set of the paired harness."""

    #: number of evaluation episodes (one start each, shared by every policy).
    episodes: int = 200
    #: seed of the evaluation starts; streams are derived so it never collides with training.
    seed: int = EVAL_SEED
    #: write the trajectory figure (trajectories.png; the grid world: policies.png).
    plots: bool = True
    #: also write policy_view.png: what the agent and the optimum do over the plant's states.
    policy_view: bool = False
    #: the start of the trajectory figure: ``'eval.start={level:2.0}'`` (tank, m) or
    #: ``'eval.start={charge:3.0,step_count:6}'`` (battery: kWh, hour); ``None``: the first
    #: evaluation start. The table is unchanged.
    start: Any = None

    def __post_init__(self) -> None:
        check_range(self.episodes > 0, "eval.episodes", self.episodes, "> 0")
        check_range(self.seed >= 0, "eval.seed", self.seed, ">= 0")


@dataclasses.dataclass
class ConditionsConfig:
    """A named set of plants one saved agent is judged on (``conditions=<name>``), each its own.

    A condition's env parameters are the agent's training env's, then ``base``, then its own.
    """

    #: the set's name (results carry it).
    name: str = ""
    #: env parameters of every condition (e.g. the training distribution switched off).
    base: dict[str, Any] = dataclasses.field(default_factory=dict)
    #: env parameter -> values: one condition for each combination (their product).
    grid: dict[str, list[Any]] = dataclasses.field(default_factory=dict)
    #: how a grid condition's name writes each parameter (``setpoint`` -> ``sp``: ``sp=3``).
    short_names: dict[str, str] = dataclasses.field(default_factory=dict)
    #: further conditions by name: condition -> its env parameters.
    extra: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)
    #: the conditions drawn side by side in ``conditions.png`` (empty: no figure).
    figure: list[str] = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class EvaluateConfig:
    """``python -m rl4eng.evaluate``: baselines (and a saved agent) against the exact optimum."""

    #: the plant (a choice of the ``env`` group).
    env: Any = MISSING
    #: the evaluation set.
    eval: EvalConfig = dataclasses.field(default_factory=EvalConfig)
    #: seed of the training starts on which the tuned baselines are tuned (never the eval starts).
    tune_seed: int = 12345
    #: a checkpoint of a trained agent to evaluate beside the baselines (``None``: baselines only).
    checkpoint: Optional[str] = None  # noqa: UP045
    #: judge on a named set of conditions instead of one plant (a choice of the ``conditions``
    #: group, e.g. ``conditions=tank_grid``; ``None``: the plant of ``env``).
    conditions: Optional[ConditionsConfig] = None  # noqa: UP045
    #: torch device of the evaluation.
    device: str = "cpu"
    #: torch CPU threads.
    threads: int = 1

    def __post_init__(self) -> None:
        check_range(self.threads > 0, "threads", self.threads, "> 0")
        check_range(self.tune_seed >= 0, "tune_seed", self.tune_seed, ">= 0")
        check_device(self.device)


#: the ``logger.backend`` choices.
LOGGER_BACKENDS = ("csv", "tensorboard", "wandb", "none")


@dataclasses.dataclass
class LoggerConfig:
    """Where the training metrics go (TorchRL loggers)."""

    #: ``csv`` (default, nothing to start), ``tensorboard``, ``wandb``, or ``none``.
    backend: str = "csv"
    #: W&B project name.
    project: str = "rl4eng"
    #: W&B mode: ``offline`` (no network needed; sync later with ``wandb sync``) or ``online``.
    wandb_mode: str = "offline"

    def __post_init__(self) -> None:
        if self.backend not in LOGGER_BACKENDS:
            raise ConfigError(
                f"logger.backend={self.backend!r} is invalid: choose one of "
                f"{', '.join(LOGGER_BACKENDS)}"
            )


@dataclasses.dataclass
class TrainConfig:
    """``python -m rl4eng.train``: train an agent and compare it with the baselines and optimum."""

    #: the plant (a choice of the ``env`` group).
    env: Any = MISSING
    #: the algorithm and its budget (a choice of the ``algo`` group).
    algo: Any = MISSING
    #: the metrics logger (a choice of the ``logger`` group).
    logger: LoggerConfig = dataclasses.field(default_factory=LoggerConfig)
    #: seed of everything random in training (network init, exploration, training starts).
    seed: int = 0
    #: several seeds in one process (``seeds=[0,1,2,3,4]``), each a run of its own in
    #: ``RUN/seed<s>/`` (:mod:`rl4eng.run.seeds`); ``None``: the one run of ``seed``.
    seeds: Optional[list[int]] = None  # noqa: UP045
    #: ``seeds=[...]`` of an agent that stacks (PPO): train the seeds together, parameters
    #: stacked, one update for all (:mod:`rl4eng.run.stacked`); ``false``: one after another,
    #: each to the results it has in a process of its own.
    stack_seeds: bool = True
    #: torch device of the whole loop: ``cpu`` or ``cuda``.
    device: str = "cpu"
    #: the final evaluation set (the standard one: 200 paired starts).
    eval: EvalConfig = dataclasses.field(default_factory=EvalConfig)
    #: episodes of each periodic evaluation (validation starts, never the final table's).
    periodic_eval_episodes: int = 50
    #: frames between checkpoints (0: at every periodic evaluation and at the end).
    checkpoint_interval: int = 0
    #: seed of the training starts on which the tuned baselines are tuned.
    tune_seed: int = 12345
    #: show the progress bar.
    progress: bool = True
    #: torch CPU threads per run; 1 is fastest for these small networks and lets parallel sweep
    #: jobs share the cores without oversubscription.
    threads: int = 1
    #: continue a stopped run: its ``checkpoint.pt`` or its run folder (``None``: a fresh run).
    #: The run goes on with the checkpoint's config (overrides given with ``resume=`` apply on
    #: top) in the checkpoint's folder, to the results of a run that was never stopped.
    resume: Optional[str] = None  # noqa: UP045

    def __post_init__(self) -> None:
        episodes = self.periodic_eval_episodes
        check_range(episodes > 0, "periodic_eval_episodes", episodes, "> 0")
        interval = self.checkpoint_interval
        check_range(interval >= 0, "checkpoint_interval", interval, ">= 0")
        check_range(self.threads > 0, "threads", self.threads, "> 0")
        check_range(self.seed >= 0, "seed", self.seed, ">= 0")
        if self.seeds is not None:
            seeds = list(self.seeds)
            fine = bool(seeds) and len(set(seeds)) == len(seeds) and min(seeds) >= 0
            check_range(fine, "seeds", seeds, "distinct seeds >= 0, at least one")
            if self.resume is not None:
                raise ConfigError(
                    f"seeds={seeds} and resume={self.resume} are both given: a seeds run "
                    "continues with resume=RUN alone (its folder records the seeds)"
                )
        check_range(self.tune_seed >= 0, "tune_seed", self.tune_seed, ">= 0")
        check_device(self.device)


def validate_config(cfg: Any, schema: type = TrainConfig) -> None:
    """Raise :class:`ConfigError` for a value of ``cfg`` that cannot work, in one line naming it.

    ``cfg`` (composed by Hydra, or a checkpoint's saved config: plain data) is built as
    ``schema``, with its algorithm's dataclass as ``algo``: each dataclass checks its own fields
    in ``__post_init__`` (:class:`rl4eng.agents.AlgoConfig` checks the algorithm's), and the
    algorithm's settings that contradict each other are refused
    (:meth:`~rl4eng.agents.AlgoConfig.check_together`). Keys the schema does not have are left
    alone.
    """
    from rl4eng.agents import AGENTS

    names = [field.name for field in dataclasses.fields(schema)]
    node = OmegaConf.merge(
        OmegaConf.structured(schema), OmegaConf.masked_copy(cfg, [n for n in names if n in cfg])
    )
    if "algo" in names:
        algo_schema = OmegaConf.structured(AGENTS[cfg.algo.name][1])
        node.algo = OmegaConf.merge(algo_schema, cfg.algo)
    checked = OmegaConf.to_object(node)
    if "algo" in names:
        from rl4eng.overrides import override_key, task_overrides

        keys = (override_key(o) for o in task_overrides())
        given = frozenset(k.removeprefix("algo.") for k in keys if k.startswith("algo."))
        checked.algo.check_together(given)  # settings that contradict each other


@functools.cache
def conf_dir() -> Path:
    """The folder of rl4eng's Hydra configs, looked up when a command first needs it.

    Installed from a wheel (``pip install .``), the configs are the package data ``rl4eng/conf``
    (pyproject maps the top-level ``conf/`` there); in a source checkout or an editable install
    they are that top-level ``conf/`` beside the package.

    Raises:
        FileNotFoundError: neither folder holds the configs; the message names both.
    """
    package = Path(__file__).resolve().parent
    searched = [package / "conf", package.parent / "conf"]
    for folder in searched:
        if (folder / "config.yaml").is_file() and (folder / "evaluate.yaml").is_file():
            return folder
    raise FileNotFoundError(
        "rl4eng's Hydra configs (config.yaml, evaluate.yaml) are not in "
        + " or ".join(str(folder) for folder in searched)
        + ": reinstall rl4eng (pip install . from a checkout, or its wheel)"
    )


def plant_config_dirs() -> list[Path]:
    """The config folders the registered plants declare (``Plant.config_dir``), in order."""
    return [
        Path(plant.config_dir).resolve()
        for plant in PLANTS.values()
        if getattr(plant, "config_dir", None) is not None
    ]


def _register_plant_search_path() -> None:
    """Put every plant's ``config_dir`` on Hydra's search path (a Hydra ``SearchPathPlugin``).

    Registered only when a plant declares one: registering makes Hydra scan its installed
    plugins now, which the built-in plants never need.
    """
    if not plant_config_dirs():
        return
    from hydra.core.plugins import Plugins
    from hydra.plugins.search_path_plugin import SearchPathPlugin

    class PlantConfigSearchPath(SearchPathPlugin):
        """The plants' own config folders, after rl4eng's ``conf/``."""

        def manipulate_search_path(self, search_path) -> None:
            for folder in plant_config_dirs():
                search_path.append(provider="rl4eng-plant", path=f"file://{folder}")

    plugins = Plugins.instance()
    name = f"{__name__}.PlantConfigSearchPath"
    if name not in plugins.class_name_to_class:
        PlantConfigSearchPath.__module__ = __name__
        plugins.register(PlantConfigSearchPath)


def seeds_label(seed: Any, seeds: Any = None) -> str:
    """A run's seeds in its folder's name (``${rl4eng_seeds:${seed},${seeds}}``): ``seed3`` for
    ``seed=3``, ``seeds0-1-2`` for ``seeds=[0,1,2]``."""
    if seeds is None or len(seeds) == 0:
        return f"seed{seed}"
    return "seeds" + "-".join(str(s) for s in seeds)


# Registered on import: a launcher's worker process (Slurm, joblib) resolves the folder's name too.
if not OmegaConf.has_resolver("rl4eng_seeds"):
    OmegaConf.register_new_resolver("rl4eng_seeds", seeds_label)


def register_configs() -> None:
    """Register every schema in Hydra's ``ConfigStore`` (idempotent), and the plants' own
    config folders on Hydra's search path."""
    from rl4eng.agents import AGENTS

    _register_plant_search_path()
    cs = ConfigStore.instance()
    for name, plant in PLANTS.items():
        schema = env_schema(plant.env_cls)
        cs.store(group="env", name=f"{name}_schema", node=schema)
        if not (conf_dir() / "env" / f"{name}.yaml").is_file():
            # A plant registered from outside the package: `env=<name>` is its schema.
            cs.store(group="env", name=name, node=schema)
    for name, (_, algo_cfg) in AGENTS.items():
        cs.store(group="algo", name=f"{name}_schema", node=algo_cfg)
        if not (conf_dir() / "algo" / f"{name}.yaml").is_file():
            # An algorithm registered from outside the package: `algo=<name>` is its defaults.
            cs.store(group="algo", name=name, node=algo_cfg)
    cs.store(group="logger", name="logger_schema", node=LoggerConfig)
    cs.store(group="conditions", name="conditions_schema", node=ConditionsConfig)
    cs.store(name="evaluate_schema", node=EvaluateConfig)
    cs.store(name="train_schema", node=TrainConfig)
