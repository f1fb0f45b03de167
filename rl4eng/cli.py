"""Glue between Hydra and rl4eng's commands: config lookup, clear errors, run folders.

Every command (``rl4eng.train``, ``rl4eng.evaluate``) goes through :func:`run_hydra`, which

1. registers the typed configs (``rl4eng.config``),
2. composes the config once *before* Hydra starts (a pre-flight check) so that an unknown choice, an
   unknown key or a wrong type ends in one line that names the fix, with exit status 2, and no run
   folder is created (Hydra's own report of these errors spans several lines),
3. hands over to ``hydra.main`` (so ``-m`` multirun, launchers and sweepers work as usual), and
4. turns a :class:`ConfigError` raised by the job into the same kind of one-line message, and
5. after a multirun (``conf/config.yaml`` registers :class:`rl4eng.sweeps.SweepFailures` as a Hydra callback)
   ends with one line naming the jobs that failed and exit status 1, if any did.

Before the pre-flight, a command may rewrite its command line (:func:`register_preparer`):
``rl4eng.train resume=RUN_DIR`` reads the checkpoint there and adds the run's env and algo
choices and its folder as ``hydra.run.dir``. The pre-flight also checks that the run folder can
be created (``hydra.run.dir``, or ``hydra.sweep.dir`` under ``-m``) and that the launcher and
sweeper choices exist.
"""

from __future__ import annotations

import errno
import functools
import importlib.util
import os
import re
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rl4eng.config import conf_dir
from rl4eng.errors import ConfigError, NonFiniteError, PlantError
from rl4eng.overrides import _preflight_overrides, override_key, task_overrides
from rl4eng.run.logs import logged

__all__ = [
    "ConfigError",
    "conf_dir",
    "disk_full_message",
    "override_key",
    "register_preparer",
    "register_validator",
    "run_dir",
    "run_hydra",
    "task_overrides",
]


def __getattr__(name: str) -> Any:
    # ``from rl4eng.cli import CONF_DIR`` keeps working, and only looks the folder up then.
    if name == "CONF_DIR":
        return conf_dir()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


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
            line = f"unknown choice {wanted}; valid choices for '{group}': {', '.join(choices)}"
            if group == "env":
                from rl4eng.plants.registry import PLUGIN_HINT

                line += f"; {PLUGIN_HINT}"
            return line
        return _one_line(str(exc).split("Config search path")[0])
    cause = exc.__cause__
    first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    if cause is not None:
        detail = _one_line(str(cause))
        detail = re.sub(r"Key '(\w+)' not in '(\w+?)Config'", r"'\1' is not a key of \2", detail)
        return f"{first.rstrip('.')}: {detail}"
    return _one_line(str(exc))


def _error_exit(message: str, hint: str = "", *, status: int = 2) -> None:
    """One ``rl4eng: error:`` line on stderr, then exit: 2 for a command that cannot run, 1 for
    one that broke in its work (a plant's physics, a non-finite result)."""
    line = _one_line(message)
    if hint:
        line = f"{line} ({hint})"
    print(f"rl4eng: error: {line}", file=sys.stderr)
    sys.exit(status)


def _user_overrides(args: list[str]) -> list[str]:
    # key=value, +key=value and ~key=value, and the deletion ~key (which has no '=').
    return [a for a in args if not a.startswith("-") and ("=" in a or a.startswith("~"))]


#: config groups a command line chooses from (``env=tank``): a choice is a name, never a path.
_GROUPS = ("env", "algo", "logger", "env_algo", "search")


def _check_choices(overrides: list[str]) -> None:
    """Refuse a path-like group choice (``env=../env/tank``) and a ``+key`` nothing reads.

    Hydra resolves ``env=../env/tank`` as a file path: it drops the tuned ``env_algo`` settings
    and, in a run folder pattern, can point outside ``outputs/``. ``+key=value`` adds a key to
    a config that no code reads, so the value would be silently ignored (not so a model's
    setting, ``+algo.model_kwargs.<key>``: the model's dataclass checks it).
    """
    for text in overrides:
        key, _, value = text.partition("=")
        name = key.lstrip("+~")
        if name in _GROUPS:
            folder = conf_dir() / name
            choices = sorted(p.stem for p in folder.glob("*.yaml")) if folder.is_dir() else []
            if key.startswith("~") and name in ("env", "algo", "logger"):
                _error_exit(f"{text} removes the {name} a run needs: choose one with {name}=NAME")
            for choice in value.split(","):
                if "/" in choice or "\\" in choice or ".." in choice:
                    _error_exit(
                        f"{name}={choice} is not a choice of '{name}': give one of "
                        f"{', '.join(choices)} (a name, not a path)"
                    )
        elif (
            key.startswith("+")
            and not key.startswith("++")
            and not name.startswith(("hydra", "algo.model_kwargs."))  # a model's setting
        ):
            _error_exit(
                f"{text} adds a key that rl4eng never reads: drop the '+' to set an existing key "
                "(`--cfg job` lists every key)"
            )


def _searchpath_overrides(args: list[str]) -> list[str]:
    """``hydra.searchpath=[...]``: folders of the user's own configs, which every check composes with."""
    return [
        o for o in _user_overrides(args) if o.split("=", 1)[0].lstrip("+~") == "hydra.searchpath"
    ]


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
        elif key == "search" and (search := conf_dir() / "search" / f"{value}.yaml").is_file():
            defaults = OmegaConf.load(search).get("defaults") or []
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


def _multirun(args: list[str]) -> bool:
    return any(a in ("-m", "--multirun") for a in args)


def _check_output_dir(hydra_cfg, multirun: bool) -> None:
    """Exit with a one-line error unless the run (or sweep) folder can be created."""
    node = hydra_cfg.sweep if multirun else hydra_cfg.run
    raw = str(node._get_node("dir")._value())
    key = "hydra.sweep.dir" if multirun else "hydra.run.dir"
    # The literal part of the folder (before the first interpolation such as ${now:...}).
    literal = raw.split("${", 1)[0]
    path = Path(literal or ".")
    if not path.is_absolute():
        path = Path.cwd() / path
    if path.exists() and not path.is_dir():
        _error_exit(f"{key}={raw} cannot be the run folder: {path} is a file, not a folder")
    ancestor = path
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        _error_exit(
            f"{key}={raw} cannot be created: {ancestor} is a file, not a folder "
            f"(give {key}= a writable folder)"
        )
    try:  # the real test (os.access says yes to root even where mkdir fails)
        probe = tempfile.mkdtemp(dir=ancestor, prefix=".rl4eng-write-test-")
        os.rmdir(probe)
    except OSError as exc:
        _error_exit(
            f"{key}={raw} cannot be created: {ancestor} is not writable ({exc.strerror}) "
            f"(give {key}= a writable folder)"
        )


def _check_hydra_choices(config_name: str, args: list[str], candidate: list[str]) -> None:
    """Unknown launcher/sweeper choices and an unwritable run folder, in one line each."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import MissingConfigException

    hydra_overrides = [
        o
        for o in _user_overrides(args)
        if o.lstrip("+~").startswith("hydra/")
        or o.split("=", 1)[0] in ("hydra.run.dir", "hydra.sweep.dir")
    ] + _searchpath_overrides(args)
    try:
        with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
            cfg = compose(
                config_name=config_name,
                overrides=[*candidate, *hydra_overrides],
                return_hydra_config=True,
            )
    except MissingConfigException as exc:
        _error_exit(_describe(exc))
    except Exception:  # anything else about Hydra's own config: Hydra reports it
        return
    finally:
        GlobalHydra.instance().clear()
    _check_output_dir(cfg.hydra, _multirun(args))


def _preflight(config_name: str, args: list[str]) -> None:
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    _check_plugins(_user_overrides(args))
    _check_choices(_user_overrides(args))
    overrides = [o for o in _user_overrides(args) if not o.lstrip("+~").startswith("hydra")]
    searchpath = _searchpath_overrides(args)
    try:
        candidates = _expand_sweeps(overrides)
    except Exception as exc:  # a syntax error in an override
        _error_exit(str(exc), "see `python -m rl4eng.train --help` for the override syntax")
    for candidate in candidates:
        try:
            with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
                cfg = compose(config_name=config_name, overrides=[*candidate, *searchpath])
            _preflight_overrides[:] = candidate
            _validate(config_name, cfg)
        except ConfigError as exc:
            _error_exit(str(exc))
        except PlantError as exc:  # the plant's physics, stepped by a check: as in the job
            _error_exit(str(exc), status=1)
        except Exception as exc:
            _error_exit(
                _describe(exc),
                f"`python -m rl4eng.{_COMMANDS[config_name]} --cfg job` lists every key",
            )
        finally:
            _preflight_overrides.clear()
            GlobalHydra.instance().clear()
    _check_hydra_choices(config_name, args, candidates[0])


_COMMANDS = {"config": "train", "evaluate": "evaluate"}
_VALIDATORS: dict[str, Callable[[Any], None]] = {}
#: the configs whose task checks its own config in the job (the validator runs in the pre-flight).
_CHECKED_BY_TASK: set[str] = set()
_PREPARERS: dict[str, Callable[[list[str]], list[str]]] = {}


def register_validator(
    config_name: str, validate: Callable[[Any], None], *, in_job: bool = True
) -> None:
    """Register a function that raises :class:`ConfigError` for impossible values of a config.

    It runs in the pre-flight (each config a sweep expands to) and, with ``in_job``, once more
    before a single run's task; ``in_job=False`` where the task checks its config itself.
    """
    _VALIDATORS[config_name] = validate
    if in_job:
        _CHECKED_BY_TASK.discard(config_name)
    else:
        _CHECKED_BY_TASK.add(config_name)


def register_preparer(config_name: str, prepare: Callable[[list[str]], list[str]]) -> None:
    """Register a function that rewrites a command's arguments before the pre-flight.

    It returns the arguments Hydra will run with, or raises :class:`ConfigError`.
    """
    _PREPARERS[config_name] = prepare


def _validate(config_name: str, cfg) -> None:
    """The registered validator of ``config_name``."""
    validate = _VALIDATORS.get(config_name)
    if validate is not None:
        validate(cfg)


def _register_launcher() -> None:
    # hydra/launcher=joblib is rl4eng's launcher (conf/hydra/launcher/joblib.yaml): it needs the
    # sweep extra (cloudpickle comes with joblib); without it, _check_plugins names the extra.
    if importlib.util.find_spec("cloudpickle") is not None:
        from rl4eng.launcher import register

        register()


def run_hydra(task: Callable[[Any], Any], *, config_name: str) -> None:
    """Run ``task(cfg)`` as a Hydra app over ``conf/<config_name>.yaml`` with clear errors."""
    import hydra

    from rl4eng._startup import imports_done
    from rl4eng.config import register_configs

    try:
        config_path = str(conf_dir())
    except FileNotFoundError as exc:
        _error_exit(str(exc))
    imports_done()
    register_configs()
    args = sys.argv[1:]
    if any(a in ("--help", "-h") for a in args):  # groups, choices, fields and their docs
        from rl4eng.help import print_help

        hint = "drop it, or give a valid one, before --help"
        return print_help(config_name, args, on_error=lambda e: _error_exit(_describe(e), hint))
    informational = any(
        a in ("--help", "-h", "--hydra-help", "--info", "--cfg", "-c") for a in args
    )
    if not informational and not any(a.startswith("--cfg") for a in args):
        prepare = _PREPARERS.get(config_name)
        if prepare is not None:
            try:
                args = prepare(args)
            except ConfigError as exc:
                _error_exit(str(exc))
            sys.argv[1:] = args
        _preflight(config_name, args)

    # After the pre-flight: registering scans the installed plugins, which would hide from
    # _check_plugins that the sweep extra is missing.
    _register_launcher()

    @functools.wraps(task)
    def job(cfg):
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        try:
            # Under multirun a job's config error is that job's failure (the task records it and
            # the launcher goes on with the other jobs): only a single run stops here.
            single = HydraConfig.get().mode != RunMode.MULTIRUN
            if single and config_name not in _CHECKED_BY_TASK:
                _validate(config_name, cfg)
            return task(cfg)
        except ConfigError as exc:
            _error_exit(str(exc))
        except (NonFiniteError, PlantError) as exc:  # a broken result or plant: one line, exit 1
            _error_exit(str(exc), status=1)
        except KeyboardInterrupt:
            print("rl4eng: interrupted", file=sys.stderr)
            sys.exit(130)
        except OSError as exc:
            full = disk_full_message(exc, run_dir())
            if full is None:
                raise
            print(f"rl4eng: error: {full}", file=sys.stderr)
            sys.exit(1)

    # logged(job): what the job prints and warns also goes to its log file (train.log).
    hydra.main(config_path=config_path, config_name=config_name, version_base="1.3")(logged(job))()


def disk_full_message(exc: BaseException, folder: Path) -> str | None:
    """One line for a write that failed on a full disk (or quota), naming the path; else None.

    A failure record cannot be written either then, so the line is all there is.
    """
    if not isinstance(exc, OSError) or exc.errno not in (errno.ENOSPC, errno.EDQUOT):
        return None
    where = exc.filename or folder
    return (
        f"{exc.strerror or os.strerror(exc.errno)}: writing {where} failed (free some space, or "
        "give hydra.run.dir= a folder on another disk); no failure record could be written"
    )


def run_dir() -> Path:
    """The folder of the current Hydra run (``outputs/<date>/<time>`` by default)."""
    from hydra.core.hydra_config import HydraConfig

    return Path(HydraConfig.get().runtime.output_dir)
