"""What the runs of one process share: the baselines, the optimum and their evaluations.

A plant's tuned baselines, its optimum and their returns on a set of evaluation starts depend on
the plant's parameters, the tuning seed and the starts, never on the run's seed: several runs in
one process (``seeds=[0,1,2,3,4]``, a multirun on Hydra's basic launcher, a sweep worker's jobs,
research code calling :func:`rl4eng.train.run` in a loop) build and evaluate them once. Each
evaluated policy runs on its own reseeded copy of the starts, so an evaluation of the baselines
made once and joined with an agent's is the evaluation of all of them together, to the bit.

Keys are the plant's full parameters (its data's content hash among them), its declaration and
the device, and for a held-out plant the plant its baselines were tuned on (``trained_on``: an
agent's conditions judged seed after seed, ``rl4eng.evaluate checkpoint=SEEDS_RUN
conditions=...``); the cache keeps the last :data:`KEPT` plants.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from collections.abc import Mapping
from typing import Any

from rl4eng.evaluate.harness import Evaluation, evaluate, reference_policies
from rl4eng.plants import plant_of

__all__ = ["KEPT", "clear", "evaluated_references", "references"]

#: plant configurations whose baselines are kept (a condition grid's 21 plants among them).
KEPT = 32
_cache: OrderedDict[str, dict[str, Any]] = OrderedDict()


def _plant_key(env) -> str:
    plant = plant_of(env)
    return json.dumps(
        [type(env).__qualname__, id(plant), str(env.device), env.params],
        sort_keys=True,
        default=str,
    )


def _entry(env, tune_seed: int, trained_on=None, retune: bool = True) -> dict[str, Any]:
    key = f"{_plant_key(env)}|tune_seed={tune_seed}"
    if trained_on is not None:
        key += f"|trained_on={_plant_key(trained_on)}|retune={bool(retune)}"
    if key in _cache:
        _cache.move_to_end(key)
    else:
        _cache[key] = {"evaluations": {}}
        while len(_cache) > KEPT:
            _cache.popitem(last=False)
    return _cache[key]


def references(env, *, tune_seed: int, trained_on=None, retune: bool = True) -> dict[str, Any]:
    """Every baseline of ``env``'s plant and its optimum (:func:`rl4eng.evaluate.reference_policies`,
    whose ``trained_on`` and ``retune`` these are), built once per plant configuration and
    tuning seed."""
    entry = _entry(env, tune_seed, trained_on, retune)
    if "policies" not in entry:
        entry["policies"] = reference_policies(
            env, tune_seed=tune_seed, trained_on=trained_on, retune=retune
        )
    return dict(entry["policies"])


def evaluated_references(
    env,
    *,
    tune_seed: int,
    episodes: int,
    seed: int,
    trained_on=None,
    retune: bool = True,
    **options: Any,
) -> Evaluation:
    """The baselines' and optimum's :func:`~rl4eng.evaluate.evaluate` on ``env``, once per plant
    configuration, tuning seed and set of starts (``options``: ``stream``, ``keep_trajectories``)."""
    entry = _entry(env, tune_seed, trained_on, retune)
    key = json.dumps([episodes, seed, options], sort_keys=True, default=str)
    if key not in entry["evaluations"]:
        policies = references(env, tune_seed=tune_seed, trained_on=trained_on, retune=retune)
        entry["evaluations"][key] = evaluate(policies, env, episodes, seed, **options)
    return entry["evaluations"][key]


def joined(shared: Evaluation, others: Evaluation) -> Evaluation:
    """One evaluation of the shared policies and ``others`` (the same plant and starts)."""
    if (shared.env_name, shared.episodes, shared.seed) != (
        others.env_name,
        others.episodes,
        others.seed,
    ):
        raise ValueError("joined evaluations must be of one plant on one set of starts")
    return Evaluation(
        shared.env_name,
        shared.episodes,
        shared.seed,
        shared.reference,
        results={**shared.results, **others.results},
    )


def evaluate_with_references(
    policies: Mapping[str, Any],
    env,
    *,
    tune_seed: int,
    episodes: int,
    seed: int,
    trained_on=None,
    retune: bool = True,
    **options: Any,
) -> tuple[Evaluation, dict[str, Any]]:
    """``policies`` and the plant's baselines and optimum on ``episodes`` starts of ``env``; the
    baselines' part made once per process (:func:`evaluated_references`; ``trained_on`` and
    ``retune`` as :func:`rl4eng.evaluate.reference_policies` takes them).

    Returns the evaluation and every policy in it (the baselines, the optimum, ``policies``).
    """
    held_out = {"trained_on": trained_on, "retune": retune}
    shared = evaluated_references(
        env, tune_seed=tune_seed, episodes=episodes, seed=seed, **held_out, **options
    )
    evaluation = joined(shared, evaluate(policies, env, episodes, seed, **options))
    return evaluation, {**references(env, tune_seed=tune_seed, **held_out), **policies}


def clear() -> None:
    """Forget every plant's baselines (a plant redefined in the same process)."""
    _cache.clear()
