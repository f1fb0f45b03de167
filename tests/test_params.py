"""The plants' parameter tables: one declaration feeds the env's checks, the config schema and --help."""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Sequence
from typing import Literal

import pytest
from conftest import assert_one_line_error

from rl4eng.config import env_schema
from rl4eng.errors import ConfigError
from rl4eng.help import env_docs, help_text
from rl4eng.plants import PLANTS, EngineeringEnv, Param, PhysicsEnv, build_env
from rl4eng.plants.params import RUNTIME_ARGS
from rl4eng.plants.tank_varying.env import TRAINING_DISTRIBUTION

#: the plants rl4eng ships with a hand-written env (the physics plants' envs are generated).
SHIPPED = {
    name: plant.env_cls
    for name, plant in PLANTS.items()
    if plant.env_cls.__module__.startswith("rl4eng.plants.")
    and not issubclass(plant.env_cls, PhysicsEnv)
}


def _keywords(env_cls: type) -> dict[str, inspect.Parameter]:
    signature = inspect.signature(env_cls.__init__)
    return {
        name: p
        for name, p in signature.parameters.items()
        if name != "self" and p.kind is p.KEYWORD_ONLY and name not in RUNTIME_ARGS
    }


def _outside(param: Param) -> object:
    """A value just outside ``param``'s declared range (``None`` when it has none)."""
    if param.choices is not None:
        return "no-such-choice"
    for bound, step in ((param.gt, 0), (param.low, -1), (param.lt, 0), (param.high, 1)):
        if bound is not None:
            return bound + step
    return None


def test_every_shipped_env_has_a_table_covering_its_constructor():
    assert {"tank", "tank_varying", "battery", "battery_market", "gridworld"} <= set(SHIPPED)
    for name, env_cls in SHIPPED.items():
        keywords = _keywords(env_cls)
        assert list(env_cls.parameters) == list(keywords), name
        for pname, param in env_cls.parameters.items():
            assert param.doc, (name, pname)
            assert param.default == keywords[pname].default, (name, pname)
        # the config schema's fields and defaults are the table's
        fields = {f.name: f for f in dataclasses.fields(env_schema(env_cls)) if f.name != "name"}
        assert list(fields) == list(env_cls.parameters), name
        for pname, f in fields.items():
            default = f.default_factory() if f.default is dataclasses.MISSING else f.default
            expected = env_cls.parameters[pname].default
            if isinstance(expected, tuple):
                expected = [list(v) if isinstance(v, tuple) else v for v in expected]
            assert default == expected, (name, pname)


def test_the_varying_tank_is_the_tanks_table_with_the_training_distribution():
    tank, varying = PLANTS["tank"].env_cls, PLANTS["tank_varying"].env_cls
    for pname, param in varying.parameters.items():
        default = TRAINING_DISTRIBUTION.get(pname, tank.parameters[pname].default)
        assert param == tank.parameters[pname].replace(default=default), pname


@pytest.mark.parametrize("name", ["tank", "tank_varying", "battery", "battery_market", "gridworld"])
def test_a_value_outside_a_declared_range_is_a_one_line_error_naming_it(name):
    env_cls = SHIPPED[name]
    checked = 0
    for pname, param in env_cls.parameters.items():
        bad = _outside(param)
        if bad is None:
            continue
        value = [bad, bad] if param.type is list else bad
        with pytest.raises(ValueError) as info:
            env_cls(**{pname: value})
        message = str(info.value)
        assert "\n" not in message, message
        assert message.startswith(f"{pname}=" if param.type is not list else f"{pname}[0]=")
        assert message.endswith(f"is out of range: it must be {param.rule()}"), message
        checked += 1
    assert checked >= 2, name  # every shipped plant has ranges to refuse


def test_a_bad_value_from_the_config_is_a_one_line_config_error():
    with pytest.raises(ConfigError) as info:
        build_env({"name": "battery", "efficiency": 1.5})
    assert str(info.value) == "env.efficiency=1.5 is out of range: it must be in (0, 1]"
    with pytest.raises(ConfigError) as info:
        build_env({"name": "tank", "action_mode": "valve"})
    assert str(info.value) == (
        "env.action_mode='valve' is out of range: it must be one of 'continuous', 'discrete'"
    )


def test_help_shows_each_table_doc_and_range():
    out = help_text("config", ["env=tank", "algo=ppo"])
    assert "  env.area: float = 1.0\n      cross-sectional area A in m^2 (> 0)." in out
    flat = " ".join(out.split())
    for pname, param in PLANTS["tank"].env_cls.parameters.items():
        assert " ".join(f"env.{pname}:".split()) in flat
        assert " ".join(f"{param.help()}.".split()) in flat, pname
    docs = env_docs(PLANTS["battery_market"].env_cls)
    assert docs["n_price_bins"] == "price-rank bins of the tabular ``state`` (in [1, 24])."
    assert docs["split"].endswith("(one of 'train', 'validation', 'test').")


def test_param_rules_and_checks():
    assert Param(1.0, gt=0.0, high=1.0).rule() == "in (0, 1]"
    assert Param(1, low=1, high=24).rule() == "in [1, 24]"
    assert Param(1.0, gt=0.0, low=0.5).rule() == "> 0 and >= 0.5"
    assert Param(0.0, "a weight", low=0.0).help() == "a weight (>= 0)"
    assert Param(3, "steps", low=1).check("n", 3.0) == 3 and Param(1.0).check("x", 2) == 2.0
    with pytest.raises(ValueError, match=r"^n=2.5 is invalid: it must be a whole number$"):
        Param(3, low=1).check("n", 2.5)
    ranged = Param(None, "a range", gt=0.0, annotation=Sequence[float] | None)
    assert ranged.check("r", None) is None and ranged.check("r", [1, 2]) == [1.0, 2.0]
    assert ranged.help() == "a range (each > 0)"
    with pytest.raises(ValueError, match=r"^r\[1\]=0.0 is out of range: it must be > 0$"):
        ranged.check("r", [1.0, 0.0])
    with pytest.raises(ValueError, match=r"^r=3 is invalid: it must be a list$"):
        ranged.check("r", 3)
    with pytest.raises(ValueError, match=r"^flag=1 is invalid: it must be true or false$"):
        Param(False).check("flag", 1)


def test_a_table_that_disagrees_with_the_signature_is_refused_when_the_class_is_made():
    with pytest.raises(TypeError, match=r"keywords without a Param: \['b'\]"):

        class _Missing(EngineeringEnv):
            parameters = {"a": Param(doc="a")}

            def __init__(self, *, a: float = 1.0, b: float = 2.0, **kwargs) -> None:
                super().__init__(**kwargs)

    class _Bound(EngineeringEnv):
        parameters = {"mode": Param(doc="the mode"), "rate": Param(doc="a rate", gt=0.0)}

        def __init__(self, *, mode: Literal["a", "b"] = "a", rate: float = 1.0, **kwargs) -> None:
            super().__init__(**kwargs)

    assert _Bound.parameters["mode"].choices == ("a", "b")
    assert _Bound.parameters["rate"].default == 1.0 and _Bound.parameters["rate"].type is float
    assert "Args:" not in (_Bound.__doc__ or "")  # a class without a docstring gets none


def test_a_float_beyond_float32_is_a_one_line_error(tmp_path, in_process_cli):
    code, _, err = in_process_cli(
        "evaluate", ["env=gridworld", "env.step_reward=1e308", f"hydra.run.dir={tmp_path / 'e'}"]
    )
    assert code == 2
    assert_one_line_error(err, "env.step_reward=1e+308", "float32")
    assert not (tmp_path / "e").exists()
