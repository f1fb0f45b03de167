"""The plant registry: name -> :class:`~rl4eng.plants.plant.Plant` declaration.

``register_plant(MyPlant)`` is the one call that makes a plant known to every command: its
``env=<name>`` config (generated from the env's signature when no ``conf/env/<name>.yaml``
exists), the baselines and optimum of the evaluation, the report's tables, its figure and its
Gymnasium id. Plants outside the package are found at start-up through the ``rl4eng.plants``
entry-point group of an installed package, or the modules named in ``RL4ENG_PLUGINS``
(comma-separated), each of which calls :func:`register_plant` when imported.
"""

from __future__ import annotations

import importlib
import os
import traceback
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

from rl4eng.errors import PluginError
from rl4eng.plants.env import EngineeringEnv
from rl4eng.plants.plant import Plant

__all__ = [
    "PLANTS",
    "PLUGIN_HINT",
    "PluginError",
    "build_env",
    "evaluation_envs",
    "get_plant",
    "load_plugins",
    "make_env",
    "plant_of",
    "register_plant",
]

#: registry: name used in configs and on the command line -> the plant's declaration.
PLANTS: dict[str, Plant] = {}


def register_plant(plant: type[Plant] | Plant) -> type[Plant] | Plant:
    """Register a plant declaration (a :class:`Plant` subclass or instance); usable as a decorator.

    Raises:
        ValueError: the declaration has no name or env, or another plant has its name.
    """
    instance = plant() if isinstance(plant, type) else plant
    name = instance.name
    env_cls = getattr(instance, "env_cls", None)
    if not name or not isinstance(env_cls, type) or not issubclass(env_cls, EngineeringEnv):
        raise ValueError(
            f"{type(instance).__name__} cannot be registered: set `name` and `env_cls` (an "
            "EngineeringEnv subclass) on the declaration"
        )
    known = PLANTS.get(name)
    if known is not None and type(known) is not type(instance):
        raise ValueError(
            f"a plant named {name!r} is registered already ({type(known).__name__}): "
            "choose another name"
        )
    if not instance.reference:
        raise ValueError(f"plant {name!r} declares no `reference` baseline (the one scoring 0)")
    PLANTS[name] = instance
    if instance.gym_id:
        try:
            from rl4eng.gym_ids import register_gym_id
        except ImportError:  # no gymnasium (the sb3 extra): nothing to register with
            pass
        else:
            register_gym_id(instance.gym_id, name)
    return plant


#: how a plant of one's own becomes a choice, said wherever an env name is unknown.
PLUGIN_HINT = (
    "a plant of your own becomes a choice through RL4ENG_PLUGINS=<module>, a module on "
    "PYTHONPATH that calls register_plant, or an 'rl4eng.plants' entry point of an installed "
    "package"
)


def get_plant(name: str) -> Plant:
    """The declaration of the plant registered as ``name``."""
    try:
        return PLANTS[name]
    except KeyError:
        raise ValueError(
            f"unknown env {name!r}: choose one of {sorted(PLANTS)}; {PLUGIN_HINT}"
        ) from None


def plant_of(env: EngineeringEnv) -> Plant:
    """The declaration of ``env``'s plant."""
    return get_plant(env.name)


def make_env(name: str, **params: Any) -> EngineeringEnv:
    """Build the env registered as ``name`` with keyword ``params`` (``batch_size``, ``seed``, ...)."""
    return get_plant(name).env_cls(**params)


def build_env(env_cfg: Any, **runtime: Any) -> EngineeringEnv:
    """Build the env of an ``env`` config node (or dict); a bad parameter is a ConfigError.

    Args:
        env_cfg: ``{"name": ..., **params}`` (an OmegaConf node or a plain dict).
        **runtime: ``batch_size``, ``seed``, ``device``.
    """
    from omegaconf import OmegaConf

    from rl4eng.errors import ConfigError, PlantError

    if OmegaConf.is_config(env_cfg):
        env_cfg = OmegaConf.to_container(env_cfg, resolve=True)
    params = dict(env_cfg)
    name = params.pop("name")
    try:
        plant = get_plant(name)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    try:
        return plant.env_cls(**params, **runtime)
    except PlantError:  # the plant's code, not a value of the config: as raised
        raise
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"env.{exc}") from None


_loaded = False


def _import_failure(exc: BaseException) -> str:
    """What went wrong importing a plugin, in one line, with the plugin's file and line."""
    if isinstance(exc, SyntaxError):
        where = f"{exc.filename}:{exc.lineno}" if exc.filename else "its source"
        return f"a syntax error at {where} ({exc.msg})"
    text = " ".join(str(exc).split()) or "no message"
    # The plugin's own line: the last frame outside rl4eng and the import machinery (an error
    # raised by register_plant is the plugin's call to it).
    package = str(Path(__file__).resolve().parents[1])
    frames = [
        f
        for f in traceback.extract_tb(exc.__traceback__)
        if "importlib" not in f.filename
        and not f.filename.startswith("<frozen")
        and not str(Path(f.filename).resolve()).startswith(package)
    ]
    where = f" at {frames[-1].filename}:{frames[-1].lineno}" if frames else ""
    return f"{type(exc).__name__}{where}: {text}"


def _load_plugin_module(module: str) -> None:
    """Import one module named in ``RL4ENG_PLUGINS``; any failure is one :class:`PluginError`."""
    try:
        importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name is not None and module.split(".")[0] != exc.name.split(".")[0]:
            # The plugin was found but imports something that is missing.
            raise PluginError(
                f"RL4ENG_PLUGINS names {module!r}, which failed on import: it needs module "
                f"{exc.name!r}, which is not installed (install it, or drop {module!r} from "
                "RL4ENG_PLUGINS)"
            ) from None
        raise PluginError(
            f"RL4ENG_PLUGINS names {module!r}, which cannot be imported (no module named "
            f"{exc.name or module!r} on the path): fix RL4ENG_PLUGINS or PYTHONPATH"
        ) from None
    except Exception as exc:  # a syntax error, a bad registration, any error of its own code
        raise PluginError(
            f"RL4ENG_PLUGINS names {module!r}, which failed on import with "
            f"{_import_failure(exc)} (fix the module, or drop it from RL4ENG_PLUGINS)"
        ) from None


def load_plugins() -> None:
    """Import the plant modules of installed packages and of ``RL4ENG_PLUGINS`` (once).

    Raises:
        PluginError: a plugin cannot be found or fails on import (one line naming it).
    """
    global _loaded
    if _loaded:
        return
    _loaded = True
    for entry in entry_points(group="rl4eng.plants"):
        try:
            entry.load()
        except Exception as exc:
            raise PluginError(
                f"the plant plugin {entry.name!r} ({entry.value}, an 'rl4eng.plants' entry point "
                f"of an installed package) failed on import with {_import_failure(exc)} (fix or "
                "uninstall that package)"
            ) from None
    for module in filter(
        None, (m.strip() for m in os.environ.get("RL4ENG_PLUGINS", "").split(","))
    ):
        _load_plugin_module(module)


def evaluation_envs(train_env: EngineeringEnv, env_cfg, *, device: str = "cpu"):
    """The plants of a run's periodic and of its final evaluation (one plant each).

    The plant may judge on other draws than it trains on (a held-out split of its data:
    :meth:`Plant.eval_params`).
    """
    from omegaconf import OmegaConf

    plant = plant_of(train_env)
    train_params = OmegaConf.to_container(env_cfg, resolve=True)
    periodic = build_env(plant.eval_params(train_params, "periodic"), batch_size=1, device=device)
    final = build_env(plant.eval_params(train_params, "final"), batch_size=1, device=device)
    return periodic, final
