"""``python -m rl4eng.train --help`` (and ``rl4eng.evaluate --help``): what can be set, and what it means.

Hydra's generic help lists every folder of ``conf/`` as a group (``evaluate`` would offer
``algo=`` and then reject it) and the ``*_schema`` entries of the typed configs as if they were
choices. This help is built from what the command really composes:

* the **config groups** its defaults list uses (``hydra:runtime.choices``), with their choices
  (Hydra's own search path, so ``hydra/launcher`` lists the plugins that are installed) and the
  one in use;
* every **field**, ``key: type = value`` and its one-line doc: the ``#:`` comment above the field
  in its dataclass (:mod:`rl4eng.config`, the algorithm's config in ``rl4eng/agents/``) or, for
  ``env.*``, the env's parameter table (doc and allowed range; the env class's ``Args:``
  docstring for an env without one). The value is the composed one (with
  ``conf/env_algo/<env>_<algo>.yaml`` and the command line's overrides applied); where it is not
  the dataclass default, that default is shown beside it.

``python -m rl4eng.train env=tank algo=ppo --help`` shows the fields of that pair.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import re
import textwrap
import types
import typing
from collections.abc import Callable, Sequence
from typing import Any

__all__ = ["dataclass_docs", "docstring_args", "env_docs", "help_text", "print_help"]

#: what each command is, for the first line of its help.
COMMANDS = {
    "config": (
        "rl4eng.train",
        "train an agent on a plant, then compare it with every baseline and the exact optimum "
        "on the standard paired evaluation set",
    ),
    "evaluate": (
        "rl4eng.evaluate",
        "every baseline of a plant against its exact optimum on the standard paired evaluation "
        "set; checkpoint=RUN puts a trained agent beside them",
    ),
}
#: Hydra's own groups worth choosing from the command line.
HYDRA_GROUPS = ("hydra/launcher", "hydra/sweeper")
#: choices that come from the `sweep` extra.
SWEEP_EXTRA = {"joblib", "submitit_local", "submitit_slurm", "slurm", "optuna"}
_WIDTH = 100


def dataclass_docs(cls: type) -> dict[str, str]:
    """Field name -> the ``#:`` comment above it, for ``cls`` and its dataclass bases.

    A comment over several ``#:`` lines is joined into one line.
    """
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            source = inspect.getsource(klass)
        except (OSError, TypeError):  # made at run time (the env schemas): no source
            continue
        pending: list[str] = []
        for line in source.splitlines():
            stripped = line.strip()
            if stripped.startswith("#:"):
                pending.append(stripped[2:].strip())
                continue
            match = re.match(r"(\w+)\s*:", stripped)
            if match and pending:
                docs[match.group(1)] = " ".join(pending)
            if not stripped.startswith("#"):
                pending = []
    return docs


def docstring_args(obj: Any) -> dict[str, str]:
    """Argument name -> its description, from the ``Args:`` section of a Google-style docstring."""
    doc = inspect.getdoc(obj) or ""
    lines = doc.splitlines()
    out: dict[str, str] = {}
    inside, name, indent = False, None, 0
    for line in lines:
        if line.strip() == "Args:":
            inside, indent = True, len(line) - len(line.lstrip())
            continue
        if not inside:
            continue
        if line.strip() and len(line) - len(line.lstrip()) <= indent:
            break  # the next section
        match = re.match(r"\s+\**(\w+):\s*(.*)", line)
        if match and len(line) - len(line.lstrip()) == indent + 4:
            name = match.group(1)
            out[name] = match.group(2).strip()
        elif name and line.strip():
            out[name] += " " + line.strip()
    return out


def _type_name(annotation: Any) -> str:
    if isinstance(annotation, str):
        return annotation
    origin = typing.get_origin(annotation)
    if origin is typing.Union or origin is types.UnionType:  # Optional[X] and X | None
        inner = [a for a in typing.get_args(annotation) if a is not type(None)]
        return f"{_type_name(inner[0])} | None"
    if origin is not None:
        args = ", ".join(_type_name(a) for a in typing.get_args(annotation))
        return f"{getattr(origin, '__name__', str(origin))}[{args}]"
    if annotation is Any:
        return "Any"
    return getattr(annotation, "__name__", str(annotation))


def _show(value: Any) -> str:
    from omegaconf import OmegaConf

    if OmegaConf.is_config(value):
        value = OmegaConf.to_container(value, resolve=False)
    if value is None:
        return "null"
    if isinstance(value, str):
        return value or "''"
    return json.dumps(value) if isinstance(value, (list, dict, bool)) else str(value)


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _fields(
    prefix: str, cls: type, cfg: Any, docs: dict[str, str], *, skip: Sequence[str] = ()
) -> list[str]:
    """The help lines of the fields of dataclass ``cls`` under ``prefix`` (nested ones expanded)."""
    from omegaconf import OmegaConf

    try:
        hints = typing.get_type_hints(cls)
    except Exception:  # an annotation that does not resolve: show it as written
        hints = {}
    lines, nested = [], []
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        key = f"{prefix}{f.name}"
        annotation = hints.get(f.name, f.type)
        if isinstance(annotation, type) and dataclasses.is_dataclass(annotation):
            doc = docs.get(f.name, "")
            nested += ["", f"{key}.*" + (f" ({doc.rstrip('.')})" if doc else "") + ":"]
            nested += _fields(f"{key}.", annotation, cfg, dataclass_docs(annotation))
            continue
        shown = _show(OmegaConf.select(cfg, key, default=None, throw_on_missing=False))
        head = f"  {key}: {_type_name(annotation)} = {shown}"
        if _show(_default(f)) != shown:
            head += f"   (dataclass default: {_show(_default(f))})"
        lines.append(head)
        doc = docs.get(f.name, "")
        if doc:
            lines += textwrap.wrap(doc, _WIDTH, initial_indent="      ", subsequent_indent="      ")
    return lines + nested


def _model_fields(algo_cls: type, cfg: Any) -> list[str]:
    """The help lines of the settings of the model ``algo.model`` names (none: no lines)."""
    from omegaconf import OmegaConf

    from rl4eng.models import MODELS

    models = MODELS.get(getattr(algo_cls, "model_kind", ""), {})
    model_cls = models.get(OmegaConf.select(cfg, "algo.model", default=None))
    if model_cls is None or not dataclasses.fields(model_cls):
        return []
    # a setting the yaml files leave out has the dataclass default
    given = OmegaConf.to_container(cfg.algo.get("model_kwargs") or {}, resolve=True)
    settings = {"algo": {"model_kwargs": {**dataclasses.asdict(model_cls()), **given}}}
    title = (inspect.getdoc(model_cls) or "").splitlines()[0]
    head = ["", f"algo.model_kwargs.* (algo.model={model_cls.name}: {title})"]
    return head + _fields(
        "algo.model_kwargs.", model_cls, OmegaConf.create(settings), dataclass_docs(model_cls)
    )


def _compose(config_name: str, overrides: Sequence[str]):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from rl4eng.config import conf_dir

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        cfg = compose(config_name=config_name, overrides=list(overrides), return_hydra_config=True)
        loader = GlobalHydra.instance().config_loader()
        choices = dict(cfg.hydra.runtime.choices)
        options = {
            group: sorted(o for o in loader.get_group_options(group) if not o.endswith("_schema"))
            for group in choices
        }
        search = sorted(loader.get_group_options("search")) if config_name == "config" else []
    GlobalHydra.instance().clear()
    return cfg, choices, options, search


def _env_algo_file(pair: str) -> str:
    """Where ``env_algo/<pair>.yaml`` is: rl4eng's ``conf/``, a plant's ``config_dir``, or the
    ``hydra.searchpath`` the command line gave."""
    from rl4eng.config import conf_dir, plant_config_dirs

    shipped = conf_dir() / "env_algo" / f"{pair}.yaml"
    if shipped.is_file():
        return f"conf/env_algo/{pair}.yaml"
    for folder in plant_config_dirs():
        if (folder / "env_algo" / f"{pair}.yaml").is_file():
            return str(folder / "env_algo" / f"{pair}.yaml")
    return f"env_algo/{pair}.yaml on hydra.searchpath"


def env_docs(env_cls: type) -> dict[str, str]:
    """Parameter name -> its doc and allowed range, wherever the plant's author wrote them: the
    env's parameter table (:attr:`~rl4eng.plants.env.EngineeringEnv.parameters`) or, for a
    parameter it does not hold, the ``Args:`` section of the env class's docstring or of its
    ``__init__``'s (the class's wins where both have one), searched up the classes it derives
    from."""
    docs: dict[str, str] = {}
    for klass in reversed(env_cls.__mro__):
        if klass is object:
            continue
        docs.update(
            docstring_args(klass.__dict__.get("__init__")) if "__init__" in klass.__dict__ else {}
        )
        docs.update(docstring_args(klass) if klass.__doc__ else {})
    table = getattr(env_cls, "parameters", None) or {}
    docs.update({name: f"{param.help()}." for name, param in table.items()})
    return docs


def help_text(config_name: str, overrides: Sequence[str] = ()) -> str:
    """The help of the command over ``conf/<config_name>.yaml``, for the given overrides."""
    from rl4eng.agents import AGENTS
    from rl4eng.config import (
        EvaluateConfig,
        LoggerConfig,
        TrainConfig,
        env_schema,
        register_configs,
    )
    from rl4eng.plants import PLANTS

    register_configs()
    command, what = COMMANDS[config_name]
    cfg, choices, options, search = _compose(config_name, overrides)
    out = [
        f"python -m {command}: {what}.",
        "",
        f"Usage: python -m {command} [GROUP=CHOICE ...] [KEY=VALUE ...]   "
        "(-m GROUP=A,B KEY=1,2: a sweep, one run per combination)",
        "",
        "Config groups (GROUP=CHOICE; * marks the choice in use):",
    ]
    order = ("env", "algo", "logger")
    groups = [g for g in choices if not g.startswith("hydra/") and g != "env_algo"]
    groups.sort(key=lambda g: order.index(g) if g in order else len(order))
    groups += [g for g in HYDRA_GROUPS if g in choices]
    width = max(len(g) for g in [*groups, "+search"]) + 2
    for group in groups:
        chosen = choices.get(group)
        names = [f"{o}*" if o == chosen else o for o in options.get(group, [])]
        extra = [o for o in options.get(group, []) if o in SWEEP_EXTRA]
        out.append(f"  {group:<{width}}{', '.join(names)}")
        if extra:
            out.append(f"  {'':<{width}}({', '.join(extra)}: pip install -e '.[sweep]')")
    if search:
        out.append(f"  {'+search':<{width}}{', '.join(search)}  (an Optuna search, with -m)")
    if config_name == "config" and cfg.env.name in PLANTS:
        from rl4eng.agents import fits

        fit = [a for a in options.get("algo", []) if a in AGENTS and fits(a, cfg.env.name)]
        out.append(f"  (algorithms that take env={cfg.env.name}'s actions: {', '.join(fit)})")
    pair = choices.get("env_algo")
    if pair:
        found = _env_algo_file(pair) if pair in options.get("env_algo", []) else None
        if found is not None:
            out.append(f"  (the pair's tuned settings apply by themselves: {found})")
        else:
            out.append(f"  (no env_algo/{pair}.yaml: the algorithm's defaults apply)")

    env_name = cfg.env.name
    out += [
        "",
        "Fields (KEY=VALUE): key: type = value in this composition (and the dataclass default",
        "where the yaml files or the command line changed it), then its doc.",
        "",
        "the run:",
    ]
    top = TrainConfig if config_name == "config" else EvaluateConfig
    skip = ("env", "algo", "logger") if config_name == "config" else ("env",)
    out += _fields("", top, cfg, dataclass_docs(top), skip=skip)
    if config_name == "config":
        out += ["", f"logger.* (logger={choices.get('logger')}):"]
        out += _fields("logger.", LoggerConfig, cfg, dataclass_docs(LoggerConfig))
        algo_cls = AGENTS[cfg.algo.name][1]
        out += ["", f"algo.* (algo={cfg.algo.name}: {inspect.getdoc(algo_cls).splitlines()[0]})"]
        out += _fields("algo.", algo_cls, cfg, dataclass_docs(algo_cls))
        out += _model_fields(algo_cls, cfg)
    plant = PLANTS.get(env_name)
    if plant is not None:
        docs = env_docs(plant.env_cls)
        docs.setdefault("name", "the plant (the choice of the env group)")
        title = (inspect.getdoc(plant.env_cls) or "").splitlines()[0]
        out += ["", f"env.* (env={env_name}: {title})"]
        out += _fields("env.", env_schema(plant.env_cls), cfg, docs)
    others = [name for name in PLANTS if name != env_name]
    out += [
        "",
        "Another plant's or algorithm's fields: put env=... "
        + ("algo=... " if config_name == "config" else "")
        + f"before --help (e.g. env={others[0] if others else env_name} --help).",
        "Hydra's own options: --cfg job (the composed config), --info, --hydra-help, "
        "-m/--multirun.",
    ]
    return "\n".join(out) + "\n"


def print_help(
    config_name: str, args: Sequence[str], *, on_error: Callable[[Exception], Any]
) -> None:
    """Print :func:`help_text` for the command line ``args`` (its ``key=value`` overrides).

    ``on_error`` gets the exception when the overrides do not compose (an unknown choice).
    """
    overrides = [a for a in args if not a.startswith("-") and "=" in a]
    try:
        text = help_text(config_name, overrides)
    except Exception as exc:
        on_error(exc)
        return
    print(text, end="")
