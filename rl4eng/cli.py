"""Glue between Hydra and rl4eng's commands: config lookup, clear errors, run folders.

Every command (``rl4eng.train``, ``rl4eng.evaluate``) goes through :func:`run_hydra`, which

1. registers the typed configs (``rl4eng.config``),
2. composes the config once *before* Hydra starts (a pre-flight check) so that an unknown choice, an
   unknown key or a wrong type ends in one line that names the fix, with exit status 2, and no run
   folder is created (Hydra's own report of these errors spans several lines),
3. hands over to ``hydra.main`` (so ``-m`` multirun, launchers and sweepers work as usual), and
4. turns a :class:`ConfigError` raised by the job into the same kind of one-line message.
"""

from __future__ import annotations

import functools
import importlib.util
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["CONF_DIR", "ConfigError", "build_env", "run_dir", "run_hydra"]


class ConfigError(ValueError):
    """A configuration value that cannot work; the message names the value and the fix."""


def _find_conf_dir() -> Path:
    # Editable install / source checkout: the top-level conf/ next to the package.
    here = Path(__file__).resolve().parent
    source = here.parent / "conf"
    if (source / "env").is_dir():
        return source
    # Regular install: pyproject maps conf/ to the package rl4eng.conf.
    spec = importlib.util.find_spec("rl4eng.conf")
    if spec is not None and spec.submodule_search_locations:
        return Path(next(iter(spec.submodule_search_locations)))
    raise FileNotFoundError(
        "rl4eng's conf/ folder was not found: reinstall with `pip install -e .`"
    )


CONF_DIR = _find_conf_dir()


def _one_line(message: str) -> str:
    """Fold a multi-line Hydra/OmegaConf message into one line, keeping what names the problem."""
    keep = []
    for line in str(message).splitlines():
        line = line.strip()
        if not line or line.startswith(("full_key", "object_type", "reference_type", "To append")):
            continue
        keep.append(line)
    return " ".join(keep)


def _describe(exc: BaseException) -> str:
    """One line for a config composition error: what is wrong and what the valid values are."""
    from hydra.errors import MissingConfigException

    if isinstance(exc, MissingConfigException):
        wanted = str(exc).split("Could not find ", 1)[-1].splitlines()[0]
        group = wanted.strip("'").rsplit("/", 1)[0]
        choices = sorted(o for o in (exc.options or []) if not o.endswith("_schema"))
        if choices:
            return f"unknown choice {wanted}; valid choices for '{group}': {', '.join(choices)}"
        return _one_line(str(exc).split("Config search path")[0])
    cause = exc.__cause__
    first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    if cause is not None:
        detail = _one_line(str(cause))
        detail = re.sub(r"Key '(\w+)' not in '(\w+?)Config'", r"'\1' is not a key of \2", detail)
        return f"{first.rstrip('.')}: {detail}"
    return _one_line(str(exc))


def _error_exit(message: str, hint: str = "") -> None:
    line = _one_line(message)
    if hint:
        line = f"{line} ({hint})"
    print(f"rl4eng: error: {line}", file=sys.stderr)
    sys.exit(2)


def _user_overrides(args: list[str]) -> list[str]:
    return [a for a in args if not a.startswith("-") and "=" in a]


def _expand_sweeps(overrides: list[str]) -> list[list[str]]:
    """Override lists to pre-flight: every value of each sweep, the others at their first value."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parsed = OverridesParser.create().parse_overrides(overrides)
    firsts, options = [], []
    for text, override in zip(overrides, parsed, strict=True):
        if override.is_sweep_override() and not override.is_hydra_override():
            try:
                values = [str(v) for v in override.sweep_string_iterator()]
            except Exception:  # range/interval sweeps (Optuna): checked by Hydra itself
                values = []
            key = override.get_key_element()
            options.append([f"{key}={v}" for v in values] or [None])
            firsts.append(options[-1][0])
        else:
            options.append([text])
            firsts.append(text)
    lists = [firsts]
    for i, values in enumerate(options):
        for v in values[1:]:
            lists.append(firsts[:i] + [v] + firsts[i + 1 :])
    return [[o for o in lst if o is not None] for lst in lists]


# ---------------------------------------------------------------- launchers and sweepers (plugins)
# Choices of hydra/launcher and hydra/sweeper that come from a plugin package of the `sweep` extra
# (``slurm`` is conf/hydra/launcher/slurm.yaml, which extends submitit_slurm). Without the package
# Hydra fails with a long "Could not find 'hydra/launcher/joblib'" that names no fix.
_PLUGINS: dict[tuple[str, str], str] = {
    ("hydra/launcher", "joblib"): "hydra_plugins.hydra_joblib_launcher",
    ("hydra/launcher", "submitit_local"): "hydra_plugins.hydra_submitit_launcher",
    ("hydra/launcher", "submitit_slurm"): "hydra_plugins.hydra_submitit_launcher",
    ("hydra/launcher", "slurm"): "hydra_plugins.hydra_submitit_launcher",
    ("hydra/sweeper", "optuna"): "hydra_plugins.hydra_optuna_sweeper",
}


def _check_plugins(overrides: list[str]) -> None:
    """Exit with a one-line error naming the extra when a chosen launcher/sweeper is missing.

    Looks at ``hydra/launcher=``/``hydra/sweeper=`` overrides and at the defaults of a search
    config (``+search=NAME``: ``conf/search/NAME.yaml`` selects the Optuna sweeper).
    """
    from omegaconf import OmegaConf

    for text in overrides:
        key, _, value = text.lstrip("+~").partition("=")
        chosen = []
        if key in ("hydra/launcher", "hydra/sweeper"):
            chosen.append((key, value))
        elif key == "search" and (CONF_DIR / "search" / f"{value}.yaml").is_file():
            defaults = OmegaConf.load(CONF_DIR / "search" / f"{value}.yaml").get("defaults") or []
            for entry in defaults:
                for group, choice in entry.items() if hasattr(entry, "items") else []:
                    group = str(group).removeprefix("override").strip().lstrip("/")
                    chosen.append((group, str(choice)))
        for group, choice in chosen:
            module = _PLUGINS.get((group, choice))
            if module is None:
                continue
            try:
                if importlib.util.find_spec(module) is not None:
                    continue
            except ModuleNotFoundError:  # no plugin at all: not even the namespace hydra_plugins
                pass
            what = f"{group}={choice}" if key == group else f"{text} uses {group}={choice}, which"
            _error_exit(f"{what} needs the sweep extra: pip install -e '.[sweep]'")


def _preflight(config_name: str, args: list[str]) -> None:
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    _check_plugins(_user_overrides(args))
    overrides = [o for o in _user_overrides(args) if not o.lstrip("+~").startswith("hydra")]
    try:
        candidates = _expand_sweeps(overrides)
    except Exception as exc:  # a syntax error in an override
        _error_exit(str(exc), "see `python -m rl4eng.train --help` for the override syntax")
    for candidate in candidates:
        try:
            with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
                cfg = compose(config_name=config_name, overrides=candidate)
            validate = _VALIDATORS.get(config_name)
            if validate is not None:
                validate(cfg)
        except ConfigError as exc:
            _error_exit(str(exc))
        except Exception as exc:
            _error_exit(
                _describe(exc),
                f"`python -m rl4eng.{_COMMANDS[config_name]} --cfg job` lists every key",
            )
        finally:
            GlobalHydra.instance().clear()


_COMMANDS = {"config": "train", "evaluate": "evaluate"}
_VALIDATORS: dict[str, Callable[[Any], None]] = {}


def register_validator(config_name: str, validate: Callable[[Any], None]) -> None:
    """Register a function that raises :class:`ConfigError` for impossible values of a config."""
    _VALIDATORS[config_name] = validate


def run_hydra(task: Callable[[Any], Any], *, config_name: str) -> None:
    """Run ``task(cfg)`` as a Hydra app over ``conf/<config_name>.yaml`` with clear errors."""
    import hydra

    from rl4eng.config import register_configs

    register_configs()
    args = sys.argv[1:]
    informational = any(
        a in ("--help", "-h", "--hydra-help", "--info", "--cfg", "-c") for a in args
    )
    if not informational and not any(a.startswith("--cfg") for a in args):
        _preflight(config_name, args)

    @functools.wraps(task)
    def job(cfg):
        try:
            validate = _VALIDATORS.get(config_name)
            if validate is not None:
                validate(cfg)
            return task(cfg)
        except ConfigError as exc:
            _error_exit(str(exc))

    hydra.main(config_path=str(CONF_DIR), config_name=config_name, version_base="1.3")(job)()


def run_dir() -> Path:
    """The folder of the current Hydra run (``outputs/<date>/<time>`` by default)."""
    from hydra.core.hydra_config import HydraConfig

    return Path(HydraConfig.get().runtime.output_dir)


def build_env(env_cfg, **runtime):
    """Build the env of an ``env`` config node, turning a bad parameter into a ConfigError."""
    from omegaconf import OmegaConf

    from rl4eng.envs import make_env

    params = OmegaConf.to_container(env_cfg, resolve=True)
    name = params.pop("name")
    try:
        return make_env(name, **params, **runtime)
    except (ValueError, TypeError) as exc:
        raise ConfigError(
            f"env.{exc}" if not str(exc).startswith("unknown") else str(exc)
        ) from None
