"""What an evaluation writes: ``results.json``, ``comparison.md`` and the plant's figures."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from rl4eng.errors import ConfigError
from rl4eng.evaluate.harness import Evaluation, evaluate
from rl4eng.io import atomic_write, write_json
from rl4eng.plants import EngineeringEnv, Plant, plant_of
from rl4eng.provenance import provenance

__all__ = ["changed_plant_line", "comparison_table", "plant_changes", "write_json", "write_outputs"]


def comparison_table(plant: Plant, summary: Mapping[str, Mapping[str, Any]]) -> str:
    """Markdown table of a results summary, best score first, with the plant's metrics."""
    header = ["policy", "return (95% CI)", "score (95% CI)"] + [m.header for m in plant.metrics]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]

    def order(item):
        value = item[1].get("score")
        return -(value if value is not None else item[1]["return_mean"])

    for name, entry in sorted(summary.items(), key=order):
        lo, hi = entry["return_ci95"]
        row = [_policy_label(name, entry), f"{entry['return_mean']:.3f} [{lo:.3f}, {hi:.3f}]"]
        value = entry.get("score")
        if value is None:
            row.append("–")
        else:
            slo, shi = entry["score_ci95"]
            row.append(f"{value:.3f} [{slo:.3f}, {shi:.3f}]")
        for metric in plant.metrics:
            value = entry["metrics"].get(metric.key)
            ok = value is not None and math.isfinite(value)
            row.append(metric.fmt.format(value) if ok else "–")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def _policy_label(name: str, entry: Mapping[str, Any]) -> str:
    """``name`` in backticks, and what it is where its label says more (``optimal (oracle)``)."""
    label = entry.get("label") or name
    return f"`{name}`" if label == name else f"`{name}` {label.removeprefix(name).strip()}"


def plant_changes(trained: Mapping[str, Any], judged: Mapping[str, Any]) -> dict[str, list[Any]]:
    """The env parameters that differ between two env configs: ``{key: [trained, judged]}``."""
    keys = sorted(set(trained) | set(judged))
    return {k: [trained.get(k), judged.get(k)] for k in keys if trained.get(k) != judged.get(k)}


def write_outputs(
    out_dir: str | Path,
    env: EngineeringEnv,
    evaluation: Evaluation,
    header: Mapping[str, Any],
    *,
    policies: Mapping[str, Any] | None = None,
    plots: bool = True,
    policy_view: bool = False,
    start: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Write ``results.json``, ``comparison.md`` and the plots of an evaluation into ``out_dir``.

    ``results.json`` is written last and atomically: its presence means the run finished.

    Args:
        out_dir: the run folder.
        env: the plant evaluated.
        evaluation: the paired evaluation (its trajectories, if kept, make the figure).
        header: what ``results.json`` starts with (``env``, ``algo``, ``seed``, ...).
        policies: the policies evaluated, by name (the figures of some plants run them).
        plots: write the plant's trajectory figure.
        policy_view: write the plant's policy view of the agent (``header["algo"]``) and the
            optimum (:meth:`~rl4eng.plants.plant.Plant.plot_policy_view`).
        start: draw the trajectory figure from this state instead of the first evaluation start
            (``eval.start``); the table is the evaluation set's either way.
    """
    plant = plant_of(env)
    out_dir = Path(out_dir)
    evaluation.check_finite()  # before anything is written: no table of NaN
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = evaluation.summary()
    results = dict(header)
    results["plant"] = plant.describe()
    results["eval"] = {"episodes": evaluation.episodes, "seed": evaluation.seed}
    results["reference"] = evaluation.reference
    results["optimal_is_exact"] = plant.optimum_is_exact(env)
    results["optimal_note"] = plant.optimum_note(env)
    results["optimal_label"] = plant.optimum_label(env)
    if "optimal" in summary:
        summary["optimal"]["label"] = results["optimal_label"]
    results["policies"] = summary
    # What made these numbers: commit, library versions, machine, command line, time.
    results["provenance"] = provenance(plant=plant)
    table = comparison_table(plant, summary)
    title = f"# {plant.title}: paired comparison on {evaluation.episodes} evaluation starts\n\n"
    note = (
        f"Score: 0 = `{evaluation.reference}`, 1 = `optimal` (dynamic programming). "
        "Intervals: 95% bootstrap over the shared starts.\n\n"
    )
    if results["optimal_note"]:
        note += results["optimal_note"] + "\n\n"
    changed = results.get("env_changed")
    if changed:
        note += changed_plant_line(changed) + "\n\n"
    atomic_write(out_dir / "comparison.md", title + note + table)
    written = []
    if plots:
        shown = evaluation
        if start:  # one episode from the chosen start, for the figure only
            shown = evaluate(
                policies or {}, env, 1, evaluation.seed, keep_trajectories=True, start=start
            )
            results["plots_start"] = dict(start)
        trajectories = {
            n: r.trajectory for n, r in shown.results.items() if r.trajectory is not None
        }
        alive = {n: r.alive for n, r in shown.results.items() if r.alive is not None}
        written += plant.plot_trajectories(
            env.with_batch(1), trajectories, alive, out_dir, policies=policies or {}
        )
    if policy_view and policies:
        # The agent beside the optimum (the baselines' memory, a PID's integral, is no map).
        viewed = {n: policies[n] for n in (header.get("algo"), "optimal") if n in policies}
        written += plant.plot_policy_view(env.with_batch(1), viewed, out_dir)
    if plots or policy_view:
        results["plots"] = [Path(p).name for p in written]
    write_json(out_dir / "results.json", results)
    return results


def changed_plant_line(changed: Mapping[str, list[Any]]) -> str:
    """One line saying that the plant judged differs from the training plant, and how."""
    diffs = ", ".join(f"{k} {a!r} -> {b!r}" for k, (a, b) in changed.items())
    return (
        f"**The plant differs from training**: {diffs}. `*_frozen` baselines are tuned for the "
        "training plant (the agent's handicap); the others and `optimal` for this one."
    )


def figure_options(cfg) -> dict[str, Any]:
    """``write_outputs``'s figure options from a command's ``eval`` config, as plain data."""
    from omegaconf import OmegaConf

    # .get: the config of a checkpoint from an older rl4eng may lack the newer options.
    start = cfg.eval.get("start")
    if start is not None:
        if not OmegaConf.is_dict(start):
            raise ConfigError(
                f"eval.start={start!r} is invalid: give the state to start from as a dict, "
                "e.g. 'eval.start={level:2.0}' (tank) or 'eval.start={charge:3.0}' (battery)"
            )
        start = OmegaConf.to_container(start, resolve=True) or None
    return {
        "plots": cfg.eval.plots,
        "policy_view": bool(cfg.eval.get("policy_view", False)),
        "start": start,
    }


def check_start(env: EngineeringEnv, start: Mapping[str, Any] | None) -> None:
    """Raise ``ConfigError`` unless ``start`` (``eval.start``) is a state ``env`` can be put in."""
    if not start:
        return
    try:
        env.with_batch(1).place(**start)
    except (ValueError, TypeError, RuntimeError) as exc:
        raise ConfigError(
            f"eval.start is not a start of the {env.name}: {exc} (give "
            "'eval.start={<state>:VALUE,...}')"
        ) from None
