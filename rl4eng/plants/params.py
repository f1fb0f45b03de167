"""A plant's parameters, declared once: each one's default, what it is (with its unit) and its range.

A :class:`Param` is one row of a plant's parameter table. The table is the one place the
parameter is described: the env checks a given value against it (a one-line ``ValueError``
naming the parameter, the value and the allowed range), the ``env=<name>`` config schema
(:func:`rl4eng.config.env_schema`) takes its fields from it and ``--help`` shows its docs and
ranges (:func:`rl4eng.help.env_docs`).

Two kinds of plant declare one:

* a :class:`~rl4eng.plants.physics.PhysicsPlant` declares its Params as class attributes, each
  with its default; the env's keyword signature is generated from them;
* a hand-written env (an :class:`~rl4eng.plants.env.EngineeringEnv` subclass) declares
  ``parameters = {name: Param(doc=..., <range>)}`` for the keyword arguments of its
  ``__init__``, where the defaults and types are written (once, where an IDE shows them): they
  are read into the table when the class is created (:func:`bind_to_signature`), and
  ``__init__`` calls :meth:`~rl4eng.plants.env.EngineeringEnv.check_parameters`. Rules between
  parameters (a range's order, a setpoint below the tank's rim) stay hand-written after it.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import numbers
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal

__all__ = [
    "FROM_SIGNATURE",
    "RUNTIME_ARGS",
    "Param",
    "args_section",
    "bind_to_signature",
    "check_values",
]

#: the largest float32: a plant parameter beyond it cannot be computed with.
FLOAT32_MAX = 3.4028234663852886e38


class _FromSignature:
    """The default of a :class:`Param` whose default is the env signature's."""

    def __repr__(self) -> str:
        return "FROM_SIGNATURE"


#: the default of a Param declared without one: it is read from the env's ``__init__`` signature.
FROM_SIGNATURE: Any = _FromSignature()

#: keyword arguments of every env that are not physical parameters of a plant.
RUNTIME_ARGS = frozenset({"batch_size", "device", "seed", "check_actions", "params"})

_SCALARS = (int, float, bool, str)


@dataclasses.dataclass(frozen=True)
class Param:
    """A physical parameter of a plant: its default, what it is (with the unit) and its range.

    It becomes a keyword argument of the plant's env (``env.capacity=3.0`` on the command line),
    is listed with ``doc`` by ``--help``, and a value outside its range is refused with a one-line
    error naming the parameter, the value and the range. A list-valued parameter's range applies
    to each entry.

    Args:
        default: the value when none is given (its type is the parameter's: float, int, bool
            or str). Left out, it is the env signature's (:data:`FROM_SIGNATURE`).
        doc: what it is, with its unit (``"heat capacity (kWh/K)"``).
        low: smallest allowed value (inclusive).
        high: largest allowed value (inclusive).
        gt: the value must be greater than this (exclusive; e.g. ``gt=0.0`` for a capacity).
        lt: the value must be less than this (exclusive).
        choices: the allowed values of a str parameter (a ``Literal`` annotation gives them).
        annotation: the parameter's type as annotated (``Sequence[float] | None``); ``None``:
            the type of ``default``. Read from the env signature with the default.
    """

    default: Any = FROM_SIGNATURE
    doc: str = ""
    low: float | None = None
    high: float | None = None
    gt: float | None = None
    lt: float | None = None
    choices: tuple[Any, ...] | None = None
    annotation: Any = None

    @property
    def type(self) -> type:
        """The parameter's type: the annotation's scalar type, else that of the default (an int
        default of a float range is float); ``list`` for a list-valued one."""
        hint = _strip_optional(self.annotation)
        if typing.get_origin(hint) is Literal:
            return type(typing.get_args(hint)[0])
        if hint in _SCALARS:
            return hint
        if hint is not None or isinstance(self.default, (list, tuple)):
            return list
        kind = type(self.default)
        if kind is int and any(
            isinstance(b, float) for b in (self.low, self.high, self.gt, self.lt)
        ):
            return float
        return kind

    @property
    def optional(self) -> bool:
        """True when ``None`` is allowed (an optional annotation, or a ``None`` default)."""
        return self.default is None or _strip_optional(self.annotation) is not self.annotation

    def rule(self) -> str:
        """The allowed range in words (``"> 0"``, ``"in [0, 1]"``), empty when any value goes."""
        lows = [(b, s) for b, s in ((self.gt, ">"), (self.low, ">=")) if b is not None]
        highs = [(b, s) for b, s in ((self.lt, "<"), (self.high, "<=")) if b is not None]
        parts = []
        if len(lows) == 1 and len(highs) == 1:
            (low, low_sign), (high, high_sign) = lows[0], highs[0]
            left, right = "(" if low_sign == ">" else "[", ")" if high_sign == "<" else "]"
            parts.append(f"in {left}{low:g}, {high:g}{right}")
        else:
            parts += [f"{sign} {bound:g}" for bound, sign in (*lows, *highs)]
        if self.choices is not None:
            parts.append("one of " + ", ".join(repr(c) for c in self.choices))
        return " and ".join(parts)

    def check(self, name: str, value: Any) -> Any:
        """``value`` converted to the parameter's type, or a one-line ``ValueError`` saying why not."""
        if value is None and self.optional:
            return None
        kind = self.type
        if kind is list:
            if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
                raise ValueError(f"{name}={value!r} is invalid: it must be a list")
            if not self._bounded:
                return value
            entry_args = typing.get_args(_strip_optional(self.annotation))
            entry_kind = entry_args[0] if entry_args and entry_args[0] in (int, float) else float
            return [self._check_one(f"{name}[{i}]", v, entry_kind) for i, v in enumerate(value)]
        return self._check_one(name, value, kind)

    def _check_one(self, name: str, value: Any, kind: type) -> Any:
        if kind in (int, float):
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise ValueError(f"{name}={value!r} is invalid: it must be a number")
            if kind is int and float(value) != int(value):
                raise ValueError(f"{name}={value!r} is invalid: it must be a whole number")
            value = kind(value)
            if not math.isfinite(value):
                raise ValueError(f"{name}={value!r} is invalid: it must be finite")
            if kind is float and abs(value) > FLOAT32_MAX:
                raise ValueError(
                    f"{name}={value!r} is out of range: the plants compute in float32, so its "
                    f"size must be at most {FLOAT32_MAX:.3g}"
                )
        elif kind is bool and not isinstance(value, bool):
            raise ValueError(f"{name}={value!r} is invalid: it must be true or false")
        elif kind is str:
            value = str(value)
        ok = (
            (self.gt is None or value > self.gt)
            and (self.low is None or value >= self.low)
            and (self.lt is None or value < self.lt)
            and (self.high is None or value <= self.high)
            and (self.choices is None or value in self.choices)
        )
        if not ok:
            raise ValueError(f"{name}={value!r} is out of range: it must be {self.rule()}")
        return value

    @property
    def _bounded(self) -> bool:
        return any(b is not None for b in (self.low, self.high, self.gt, self.lt, self.choices))

    def help(self) -> str:
        """The ``--help`` line: the doc and the range (``each`` entry's, for a list)."""
        rule = self.rule()
        if rule and self.type is list:
            rule = f"each {rule}"
        return f"{self.doc} ({rule})" if rule else self.doc

    def replace(self, **changes: Any) -> Param:
        """A copy with ``changes`` (``default=...`` for a variant of a plant)."""
        return dataclasses.replace(self, **changes)


def _strip_optional(hint: Any) -> Any:
    """``X`` of ``X | None`` (``hint`` itself when it is not optional)."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        inner = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(inner) == 1:
            return inner[0]
    return hint


def check_values(table: Mapping[str, Param], values: Mapping[str, Any]) -> dict[str, Any]:
    """Every parameter of ``table`` checked and converted, from ``values`` or its default.

    Raises:
        ValueError: one line naming the first parameter out of its range, its value and the
            range.
    """
    return {
        name: param.check(name, values.get(name, param.default)) for name, param in table.items()
    }


def bind_to_signature(
    table: Mapping[str, Param], function: Callable[..., Any], *, where: str
) -> dict[str, Param]:
    """``table`` with each Param's default and annotation read from ``function``'s signature.

    The table and the keyword arguments of ``function`` (those besides the runtime ones:
    ``batch_size``, ``device``, ``seed``, ``check_actions``) must name the same parameters;
    the result is in the signature's order. A ``Literal`` annotation gives the choices. A
    ``function`` that takes only ``**kwargs`` (a variant passing them on) leaves ``table`` as it
    is, each Param with its own default.

    Raises:
        TypeError: a keyword without a Param, a Param without a keyword, or a Param left
            without a default; the message starts with ``where``.
    """
    signature = inspect.signature(function)
    keywords = {
        name: p
        for name, p in signature.parameters.items()
        if name != "self"
        and p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL)
        and name not in RUNTIME_ARGS
    }
    if not keywords:
        missing = [name for name, p in table.items() if p.default is FROM_SIGNATURE]
        if missing:
            raise TypeError(f"{where}: the parameters {missing} have no default")
        return dict(table)
    undeclared = [name for name in keywords if name not in table]
    unknown = [name for name in table if name not in keywords]
    if undeclared or unknown:
        raise TypeError(
            f"{where}: the parameter table and __init__ disagree (keywords without a Param: "
            f"{undeclared}; Params without a keyword: {unknown})"
        )
    hints = typing.get_type_hints(function)
    bound = {}
    for name, keyword in keywords.items():
        param = table[name]
        changes: dict[str, Any] = {}
        if param.default is FROM_SIGNATURE:
            if keyword.default is inspect.Parameter.empty:
                raise TypeError(f"{where}: {name} has no default")
            changes["default"] = keyword.default
        if param.annotation is None and name in hints:
            changes["annotation"] = hints[name]
            hint = _strip_optional(hints[name])
            if typing.get_origin(hint) is Literal and param.choices is None:
                changes["choices"] = typing.get_args(hint)
        bound[name] = param.replace(**changes) if changes else param
    return bound


def args_section(table: Mapping[str, Param], *, indent: str = "    ") -> str:
    """The Google-style ``Args:`` section of ``table`` (for an env class's docstring)."""
    lines = [f"{indent}Args:"]
    lines += [f"{indent}    {name}: {param.help()}." for name, param in table.items()]
    lines.append(
        f"{indent}    **kwargs: ``batch_size``, ``device``, ``seed``, ``check_actions`` (see "
        "``EngineeringEnv``)."
    )
    return "\n".join(lines)
