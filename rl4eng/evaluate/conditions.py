"""Condition sets: one agent (or the baselines alone) judged on many plants, each paired.

``python -m rl4eng.evaluate [checkpoint=RUN] conditions=<set>`` (``conf/conditions/``): every
condition is its own plant, evaluated on the same paired starts with the baselines tuned on the
training plant and the condition's own optimum.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rl4eng.errors import ConfigError, NonFiniteError
from rl4eng.evaluate.harness import Evaluation, agent_result_name
from rl4eng.evaluate.saved import judged_envs
from rl4eng.io import atomic_write, write_json
from rl4eng.plants import EngineeringEnv, Plant, build_env, plant_of
from rl4eng.run import shared
from rl4eng.run.checkpoint import load_checkpoint, resolve_checkpoint
from rl4eng.stats import paired_win_probability

__all__ = ["condition_envs", "condition_params", "conditions_table", "evaluate_conditions"]


def _show_value(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def condition_params(conditions: Any) -> dict[str, dict[str, Any]]:
    """The conditions of a ``conditions`` config, by name: each one's own env parameters.

    The ``grid`` gives one condition per combination of its values, named from them
    (``sp=3 k=0.4 noise=0`` with ``short_names``); ``extra`` adds conditions by name.
    """
    from omegaconf import OmegaConf

    if OmegaConf.is_config(conditions):
        conditions = OmegaConf.to_container(conditions, resolve=True)
    grid = dict(conditions.get("grid") or {})
    short = dict(conditions.get("short_names") or {})
    out: dict[str, dict[str, Any]] = {}
    for values in itertools.product(*grid.values()):
        params = dict(zip(grid, values, strict=True))
        name = " ".join(f"{short.get(k, k)}={_show_value(v)}" for k, v in params.items())
        out[name] = params
    for name, params in (conditions.get("extra") or {}).items():
        if name in out:
            raise ConfigError(f"conditions.extra.{name} is also a grid condition: rename it")
        out[str(name)] = dict(params or {})
    if not out:
        raise ConfigError("the conditions set is empty: give conditions.grid or conditions.extra")
    return out


def condition_envs(
    conditions: Any, base_params: Mapping[str, Any]
) -> dict[str, tuple[dict[str, Any], dict[str, Any]]]:
    """name -> (the condition's own parameters, the full env config it is judged on)."""
    from omegaconf import OmegaConf

    common = conditions.get("base") or {}
    if OmegaConf.is_config(common):
        common = OmegaConf.to_container(common, resolve=True)
    known = set(base_params)
    out = {}
    for name, own in condition_params(conditions).items():
        unknown = sorted(set(common) - known) + sorted(set(own) - known)
        if unknown:
            raise ConfigError(
                f"condition {name!r}: {', '.join(unknown)} is not a parameter of "
                f"env={base_params.get('name')}: `python -m rl4eng.evaluate "
                f"env={base_params.get('name')} --cfg job` lists them"
            )
        out[name] = (own, {**base_params, **common, **own})
    return out


def conditions_table(results: Mapping[str, Any]) -> str:
    """Markdown table of a condition set: condition by policy (scores), worst condition last.

    Rows are sorted by the lead policy's score (the agent, else the first tuned baseline), best
    first; the columns are the lead and the plant's tuned baselines (``results["compared"]``; the
    others are in ``results.json``), then the probability that the agent beats each of them on a
    paired start, then what 1 is.
    """
    conditions = results["conditions"]
    lead = results["lead"]
    shown = list(results["compared"])
    beaten = [n for n in shown if n != lead] if results.get("agent") else []
    header = ["condition", *[f"`{n}`" for n in shown]]
    header += [f"P(`{lead}` > `{b}`)" for b in beaten] + ["1 = (score against)"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]

    def lead_score(item) -> float:
        value = item[1]["policies"].get(lead, {}).get("score")
        return -math.inf if value is None else value

    for name, entry in sorted(conditions.items(), key=lead_score, reverse=True):
        policies = entry["policies"]
        row = [name]
        for n in shown:
            value = policies.get(n, {}).get("score")
            row.append("–" if value is None else f"{value:.3f}")
        for b in beaten:
            p = policies[lead].get("p_beats", {}).get(b)
            row.append("–" if p is None else f"{p:.2f}")
        row.append(f"`{entry['optimal_label']}`")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def evaluate_conditions(cfg, out_dir: Path) -> dict[str, Any]:
    """``python -m rl4eng.evaluate [checkpoint=RUN] conditions=<set>``: one agent, many plants.

    Each condition is its own plant (the agent's training env, then the set's ``base``, then the
    condition's parameters), evaluated on the same paired starts (``eval.seed``) with the plant's
    baselines *tuned on the training env* (the agent's footing: nothing is re-tuned for a held-out
    condition) and the condition's own optimum (exact, or an oracle bound, as labelled). Without a
    checkpoint, the baselines alone on ``env``'s conditions.

    Writes ``results.json`` (``conditions.<name>.params`` and ``.policies.<policy>.score``,
    return, metrics, and the agent's ``p_beats`` per baseline), ``comparison.md`` and, for the
    set's ``figure`` conditions, ``conditions.png``; prints the table.
    """
    who = _judged_agent(cfg)
    envs = condition_envs(cfg.conditions, who.judged)
    figure = set(cfg.conditions.get("figure") or [])
    conditions: dict[str, Any] = {}
    shown: dict[str, tuple[EngineeringEnv, Evaluation]] = {}
    for name, (own, params) in envs.items():
        keep = bool(cfg.eval.plots) and name in figure
        conditions[name], env, evaluation = _judge_condition(cfg, who, name, own, params, keep)
        if keep:
            shown[name] = (env, evaluation)
    results = _condition_results(cfg, who, conditions)
    _write_conditions(cfg, results, plant_of(who.train_env), shown, out_dir)
    return results


@dataclass
class _JudgedAgent:
    """The agent a condition set judges (``None``: the baselines alone) and its training plant."""

    agent: Any
    #: the agent's name in the results (:func:`~rl4eng.evaluate.harness.agent_result_name`).
    key: str | None
    #: the training plant's env config, and the one the conditions start from.
    trained: dict[str, Any]
    judged: dict[str, Any]
    train_env: EngineeringEnv
    tune_seed: int
    run_seed: int | None


def _judged_agent(cfg) -> _JudgedAgent:
    """The checkpoint's agent and its training plant, or ``env``'s plant and no agent."""
    from omegaconf import OmegaConf

    agent = None
    if cfg.checkpoint is not None:
        payload = load_checkpoint(cfg.checkpoint, map_location=cfg.device)
        agent, trained, judged = judged_envs(cfg, payload)
        tune_seed, run_seed = payload["config"]["tune_seed"], int(payload["config"]["seed"])
    else:
        trained = judged = OmegaConf.to_container(cfg.env, resolve=True)
        tune_seed, run_seed = cfg.tune_seed, None
    train_env = build_env(trained, batch_size=1, device=cfg.device)
    key = None if agent is None else agent_result_name(agent.name, trained)
    return _JudgedAgent(agent, key, trained, judged, train_env, tune_seed, run_seed)


def _judge_condition(
    cfg, who: _JudgedAgent, name: str, own: dict[str, Any], params: dict[str, Any], keep: bool
) -> tuple[dict[str, Any], EngineeringEnv, Evaluation]:
    """One condition's paired evaluation: its entry of ``results.json``, its env, the evaluation.

    ``keep``: keep the trajectories (a condition of the set's figure).
    """
    try:
        env = build_env(params, batch_size=1, device=cfg.device)
    except ConfigError as exc:
        raise ConfigError(f"condition {name!r}: {exc}") from None
    agent = who.agent
    if agent is not None:
        reads = tuple(agent.eval_policy.in_keys)
        problem = plant_of(who.train_env).variant_error(who.train_env, env, reads=reads)
        if problem is not None:
            raise ConfigError(
                f"condition {name!r}: the agent of checkpoint={cfg.checkpoint} cannot act on "
                f"it: {problem}; change only parameters that keep what the agent observes"
            )
    # The baselines' part once per process (the seeds of a seeds run judged one after another),
    # the baselines tuned on the training plant (not re-tuned for the held-out one).
    held_out = {"tune_seed": who.tune_seed, "trained_on": who.train_env, "retune": False}
    starts = {"episodes": cfg.eval.episodes, "seed": cfg.eval.seed, "keep_trajectories": keep}
    if agent is None:
        evaluation = shared.evaluated_references(env, **held_out, **starts)
    else:
        evaluation, _ = shared.evaluate_with_references(
            {who.key: agent.eval_policy}, env, **held_out, **starts
        )
    try:
        evaluation.check_finite()
    except NonFiniteError as exc:
        raise NonFiniteError(f"condition {name!r}: {exc}") from None
    summary = evaluation.summary()
    if who.key is not None:
        mine = summary[who.key]["returns"]
        summary[who.key]["p_beats"] = {
            other: paired_win_probability(mine, entry["returns"])
            for other, entry in summary.items()
            if other not in (who.key, "optimal")
        }
    cond_plant = plant_of(env)
    summary["optimal"]["label"] = cond_plant.optimum_label(env)
    entry = {
        "params": own,
        "env_params": params,
        "optimal_is_exact": cond_plant.optimum_is_exact(env),
        "optimal_label": cond_plant.optimum_label(env),
        "optimal_note": cond_plant.optimum_note(env),
        "policies": summary,
    }
    return entry, env, evaluation


def _condition_results(cfg, who: _JudgedAgent, conditions: dict[str, Any]) -> dict[str, Any]:
    """``results.json`` of a condition set: who was judged, how, and every condition's entry."""
    plant = plant_of(who.train_env)
    lead = who.key or next(iter(plant.tuned_baselines), plant.reference)
    first = next(iter(conditions.values()))["policies"]
    compared = [n for n in dict.fromkeys([lead, *plant.tuned_baselines]) if n in first]
    results: dict[str, Any] = {
        "env": who.train_env.name,
        "algo": None if who.agent is None else who.agent.name,
        "agent": who.key,
        "lead": lead,
        "compared": compared,
        "seed": who.run_seed,
        "checkpoint": None if who.agent is None else str(resolve_checkpoint(cfg.checkpoint)),
        "conditions_name": cfg.conditions.get("name") or None,
        "train_env_params": who.trained,
        "plant": plant.describe(),
        "eval": {"episodes": int(cfg.eval.episodes), "seed": int(cfg.eval.seed)},
        "reference": plant.reference,
        "conditions": conditions,
    }
    scores = {n: c["policies"].get(lead, {}).get("score") for n, c in conditions.items()}
    finite = {n: v for n, v in scores.items() if v is not None}
    results["worst_condition"] = min(finite, key=finite.get) if finite else None
    return results


def _write_conditions(
    cfg,
    results: dict[str, Any],
    plant: Plant,
    shown: Mapping[str, tuple[EngineeringEnv, Evaluation]],
    out_dir: Path,
) -> None:
    """Write ``comparison.md``, ``results.json`` and the figure of ``shown``; print the table."""
    conditions, agent_key = results["conditions"], results["agent"]
    table = conditions_table(results)
    who = f"`{agent_key}` (trained on env={results['env']})" if agent_key else "the baselines"
    title = (
        f"# {plant.title}: {who} on {len(conditions)} conditions"
        f"{' (' + results['conditions_name'] + ')' if results['conditions_name'] else ''}, "
        f"{cfg.eval.episodes} paired evaluation starts each\n\n"
    )
    note = (
        f"Score: 0 = `{plant.reference}`, 1 = the condition's `optimal` (last column: an exact "
        "DP, or an oracle bound where it says so). Every baseline is tuned on the training env, "
        "not on the condition. P(a > b): the share of starts on which a beats b.\n\n"
    )
    notes = sorted({c["optimal_note"] for c in conditions.values() if c["optimal_note"]})
    note += "".join(f"{n}\n\n" for n in notes)
    out_dir.mkdir(parents=True, exist_ok=True)
    if shown:
        order = [n for n in (cfg.conditions.get("figure") or []) if n in shown]
        results_of = {n: shown[n][1].results for n in order}
        written = plant.plot_conditions(
            {n: shown[n][0] for n in order},
            {n: {p: r.trajectory for p, r in results_of[n].items()} for n in order},
            {n: {p: r.alive for p, r in results_of[n].items()} for n in order},
            out_dir / "conditions.png",
            lead=results["lead"],
        )
        results["plots"] = [Path(p).name for p in written]
    atomic_write(out_dir / "comparison.md", title + note + table)
    write_json(out_dir / "results.json", results)
    print(table, end="")
    for line in notes:
        print(line.replace("**", ""))
    print(f"results written to {out_dir}")
