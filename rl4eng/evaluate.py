"""The paired evaluation harness: every policy from the same starts, against the exact optimum.

``evaluate(policies, env)`` runs each policy on the same ``episodes`` initial states (the env is
re-seeded with the same evaluation stream before each policy, so the starts, and any noise, are
identical: *common random numbers*), and returns per-episode returns and engineering metrics with
bootstrap confidence intervals. Differences between policies are therefore paired, which the
chapter's own RL-vs-PID comparison was not (its ``run_episode_and_record`` re-drew the start it
meant to fix).

``score = (R - R_ref) / (R_opt - R_ref)`` puts every result on one scale: 0 is the reference
baseline (PID for the tank, hold for the battery, random for the grid world), 1 the exact optimum.

Command line (Hydra)::

    python -m rl4eng.evaluate env=tank                    # baselines vs optimum
    python -m rl4eng.evaluate checkpoint=outputs/.../checkpoint.pt   # a trained agent beside them
    python -m rl4eng.evaluate checkpoint=RUN conditions=tank_grid    # ... on a grid of conditions

writes ``results.json``, ``comparison.md`` and the plots into the run folder.
"""

from __future__ import annotations

if __name__ == "__main__":  # the command: before the 3 s of imports, Ctrl-C exits in one line
    from rl4eng._startup import exit_quietly_on_interrupt

    exit_quietly_on_interrupt()

import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from rl4eng.errors import ConfigError, NonFiniteError
from rl4eng.io import atomic_write, write_json
from rl4eng.plants import EngineeringEnv, Plant, build_env, get_plant, plant_of
from rl4eng.provenance import provenance
from rl4eng.run.checkpoint import (
    checkpoint_in_use,
    load_checkpoint,
    resolve_checkpoint,
    restore_agent,
)
from rl4eng.seeding import derive_seed
from rl4eng.stats import bootstrap_ci, paired_win_probability, score

__all__ = [
    "Evaluation",
    "PolicyResult",
    "comparison_table",
    "condition_params",
    "conditions_table",
    "evaluate",
    "evaluate_conditions",
    "reference_policies",
    "rollout_episodes",
    "score_against",
    "write_json",
    "write_outputs",
]


@dataclass
class PolicyResult:
    """What one policy did on the evaluation set (one entry per episode)."""

    returns: torch.Tensor
    metrics: dict[str, torch.Tensor]
    trajectory: TensorDictBase | None = None
    alive: torch.Tensor | None = None


@dataclass
class Evaluation:
    """Results of :func:`evaluate` for a set of policies on one evaluation set."""

    env_name: str
    episodes: int
    seed: int
    reference: str
    results: dict[str, PolicyResult] = field(default_factory=dict)

    def score(self, returns: np.ndarray | torch.Tensor) -> float | None:
        """Score of mean returns: 0 = reference, 1 = optimum (``None`` if either is missing)."""
        if self.reference not in self.results or "optimal" not in self.results:
            return None
        ref = float(self.results[self.reference].returns.double().mean())
        opt = float(self.results["optimal"].returns.double().mean())
        return score(float(np.mean(np.asarray(returns, dtype=np.float64))), ref, opt)

    def check_finite(self) -> None:
        """Raise :class:`NonFiniteError` if a policy's return is NaN or infinite.

        A table of NaN is no result: a plant whose reward is NaN, or a policy that drives it
        where its physics breaks down, is named instead of being written up.
        """
        bad = []
        for name, result in self.results.items():
            returns = torch.as_tensor(result.returns).double()
            broken = int((~torch.isfinite(returns)).sum())
            if broken:
                bad.append(f"{name} on {broken} of {returns.numel()}")
        if bad:
            raise NonFiniteError(
                f"the returns on env={self.env_name} are not finite (NaN or inf: "
                f"{', '.join(bad)} episodes), so there is no result to write; check the plant's "
                "parameters (a NaN or an infinite value) and its reward"
            )

    def summary(self) -> dict[str, dict[str, Any]]:
        """JSON-ready statistics per policy: means, 95% bootstrap intervals, score, metrics."""
        out: dict[str, dict[str, Any]] = {}
        have_score = self.reference in self.results and "optimal" in self.results
        if have_score:
            ref = self.results[self.reference].returns.double().numpy()
            opt = self.results["optimal"].returns.double().numpy()
        for name, res in self.results.items():
            returns = res.returns.double().numpy()
            entry: dict[str, Any] = {
                "return_mean": float(returns.mean()),
                "return_ci95": list(bootstrap_ci(returns)),
                "return_std": float(returns.std()),
                "score": self.score(returns) if have_score else None,
                "score_ci95": None,
            }
            if entry["score"] is not None:
                if name in (self.reference, "optimal"):
                    entry["score_ci95"] = [entry["score"], entry["score"]]
                else:
                    # Paired bootstrap: the same resampled starts for the policy, reference and
                    # optimum.
                    entry["score_ci95"] = list(
                        bootstrap_ci(
                            (returns, ref, opt),
                            lambda r, rr, ro: score(r.mean(-1), rr.mean(-1), ro.mean(-1)),
                        )
                    )
            metrics = {k: v.double().numpy() for k, v in res.metrics.items()}
            entry["metrics"] = {k: float(v.mean()) for k, v in metrics.items()}
            entry["metrics_ci95"] = {k: list(bootstrap_ci(v)) for k, v in metrics.items()}
            entry["returns"] = [float(r) for r in returns]
            out[name] = entry
        get_plant(self.env_name).derive_metrics(out)
        return out


def rollout_episodes(
    env: EngineeringEnv, policy, *, seed: int, start: Mapping[str, Any] | None = None
) -> tuple[TensorDictBase, torch.Tensor]:
    """Run one episode per plant of ``env`` with ``policy``, from the starts of ``seed``.

    The env is re-seeded and reset (then, with ``start``, every plant is placed in that state:
    :meth:`~rl4eng.plants.env.EngineeringEnv.place`), and stepped ``env.max_steps`` times without
    auto-reset. A plant that finishes early keeps stepping; ``alive`` masks those steps out.

    Returns:
        ``(trajectory, alive)``: the stacked transitions, shape ``(*batch, max_steps)``, and the
        boolean mask of the transitions inside the first episode.
    """
    env.set_seed(seed)
    td = env.reset()
    if start:
        td = env.place(**start)
    steps = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(env.max_steps):
            td = policy(td)
            if not steps:
                _check_action(env, td)
            td = env.step(td)
            steps.append(td)
            td = step_mdp(td, keep_other=True)
    trajectory = torch.stack(steps, dim=-1)
    done = trajectory["next", "done"][..., 0].long()
    alive = (done.cumsum(-1) - done) == 0
    return trajectory, alive


def _check_action(env: EngineeringEnv, td: TensorDictBase) -> None:
    """A policy's first action has the env's action shape, or a one-line ValueError says so.

    A continuous action of shape ``(B,)`` where the plant takes ``(B, 1)`` broadcasts through
    the dynamics and only failed, after the whole rollout, deep inside the statistics.
    """
    action = td.get("action", None)
    want = tuple(env.action_spec.shape)
    if action is None or tuple(action.shape) != want:
        got = "no 'action'" if action is None else f"an action of shape {tuple(action.shape)}"
        raise ValueError(
            f"the policy wrote {got}, but the {env.name} plant (batch {tuple(env.batch_size)}) "
            f"takes actions of shape {want}: write td['action'] with that shape"
        )


def evaluate(
    policies: Mapping[str, Any],
    env: EngineeringEnv,
    episodes: int = 200,
    seed: int = 1000,
    *,
    stream: str = "eval",
    keep_trajectories: bool = False,
    start: Mapping[str, Any] | None = None,
) -> Evaluation:
    """Evaluate ``policies`` on the same ``episodes`` starts of ``env``'s plant.

    Args:
        policies: name -> policy (a TensorDict module that writes ``"action"``). Include the
            env's reference baseline and ``"optimal"`` to get scores.
        env: any env of the plant; its parameters are reused with ``episodes`` plants.
        episodes: number of evaluation starts.
        seed: evaluation seed; the starts come from the stream ``derive_seed(seed, stream)``.
        stream: ``"eval"`` for the final tables; ``"validation"`` for the periodic evaluations
            during training, so that what is watched (or selected) while training is never the
            set of starts the final table is judged on.
        keep_trajectories: keep the stacked trajectories (for plots).
        start: a state every episode starts from instead (``{"level": 2.0}``; see
            :meth:`~rl4eng.plants.env.EngineeringEnv.place`), for a figure from a chosen start.
    """
    if episodes <= 0:
        raise ValueError(f"episodes={episodes} is invalid: it must be > 0")
    eval_env = env.with_batch(episodes, seed=0)
    stream = derive_seed(seed, stream)
    evaluation = Evaluation(env.name, episodes, seed, plant_of(env).reference)
    for name, policy in policies.items():
        # A policy with its own random stream (the random baseline) restarts it, so that every
        # evaluation of it is reproducible and paired, however often it was evaluated before.
        if callable(getattr(policy, "reset_seed", None)):
            policy.reset_seed()
        try:
            trajectory, alive = rollout_episodes(eval_env, policy, seed=stream, start=start)
        except ValueError as exc:
            if "takes actions of shape" not in str(exc):
                raise
            raise ValueError(f"policy {name!r}: {exc}") from None
        reward = trajectory["next", "reward"][..., 0]
        returns = (reward * alive).sum(-1)
        metrics = eval_env.episode_metrics(trajectory, alive)
        evaluation.results[name] = PolicyResult(
            returns=returns.cpu(),
            metrics={k: v.cpu() for k, v in metrics.items()},
            trajectory=trajectory.cpu() if keep_trajectories else None,
            alive=alive.cpu() if keep_trajectories else None,
        )
    return evaluation


def reference_policies(
    env: EngineeringEnv,
    *,
    tune_seed: int = 12345,
    trained_on: EngineeringEnv | None = None,
    retune: bool = True,
) -> dict[str, Any]:
    """Every baseline of ``env``'s plant and its optimum, by their result names.

    Args:
        env: the plant the policies run on.
        tune_seed: seed of the training starts the tuned baselines are tuned on.
        trained_on: the plant an agent was trained on, when ``env`` differs from it. Each tuned
            baseline then also appears as ``<name>_frozen``: tuned for the training plant, the
            same handicap the frozen agent has, beside the one re-tuned for ``env``.
        retune: ``False`` (with ``trained_on``): the tuned baselines are only those tuned on
            ``trained_on``, under their own names (a held-out condition: the controllers are
            tuned on the training plants, like the agent).
    """
    plant = plant_of(env)
    seed = derive_seed(tune_seed, "tune") % (2**31)
    if trained_on is not None and not retune:
        policies = dict(plant.baselines(env, tune_seed=seed, tuned_on=trained_on))
        policies["optimal"] = plant.optimum(env)
        return policies
    policies = dict(plant.baselines(env, tune_seed=seed))
    if trained_on is not None:
        frozen = plant.baselines(env, tune_seed=seed, tuned_on=trained_on)
        policies.update(
            {f"{name}_frozen": frozen[name] for name in plant.tuned_baselines if name in frozen}
        )
    policies["optimal"] = plant.optimum(env)
    return policies


def score_against(value: float, returns: Mapping[str, float], reference: str) -> float | None:
    """The score of a mean return ``value`` against the mean ``returns`` of the references."""
    ref, opt = returns.get(reference), returns.get("optimal")
    return None if ref is None or opt is None else score(value, ref, opt)


# ---------------------------------------------------------------------------------- writing results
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
    results["provenance"] = provenance()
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


# ---------------------------------------------------------------------------------- condition sets
def _show_value(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def agent_result_name(algo: str, trained: Mapping[str, Any]) -> str:
    """The name of an agent in the results: ``<algo>``, or ``<algo>_oracle`` for an agent that
    observed the plant's hidden parameters (``env.oracle_observation``), an oracle too."""
    return f"{algo}_oracle" if trained.get("oracle_observation") else algo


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


def _condition_envs(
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
    from omegaconf import OmegaConf

    agent = None
    if cfg.checkpoint is not None:
        payload = load_checkpoint(cfg.checkpoint, map_location=cfg.device)
        agent, trained, judged = _judged_envs(cfg, payload)
        tune_seed, run_seed = payload["config"]["tune_seed"], int(payload["config"]["seed"])
    else:
        trained = judged = OmegaConf.to_container(cfg.env, resolve=True)
        tune_seed, run_seed = cfg.tune_seed, None
    train_env = build_env(trained, batch_size=1, device=cfg.device)
    plant = plant_of(train_env)
    envs = _condition_envs(cfg.conditions, judged)
    agent_key = None if agent is None else agent_result_name(agent.name, trained)
    conditions: dict[str, Any] = {}
    trajectories: dict[str, dict[str, Any]] = {}
    cond_envs: dict[str, EngineeringEnv] = {}
    figure = set(cfg.conditions.get("figure") or [])
    for name, (own, params) in envs.items():
        try:
            env = build_env(params, batch_size=1, device=cfg.device)
        except ConfigError as exc:
            raise ConfigError(f"condition {name!r}: {exc}") from None
        if agent is not None:
            problem = plant.variant_error(train_env, env, reads=tuple(agent.eval_policy.in_keys))
            if problem is not None:
                raise ConfigError(
                    f"condition {name!r}: the agent of checkpoint={cfg.checkpoint} cannot act on "
                    f"it: {problem}; change only parameters that keep what the agent observes"
                )
        policies = reference_policies(env, tune_seed=tune_seed, trained_on=train_env, retune=False)
        if agent is not None:
            policies[agent_key] = agent.eval_policy
        keep = bool(cfg.eval.plots) and name in figure
        evaluation = evaluate(
            policies, env, cfg.eval.episodes, cfg.eval.seed, keep_trajectories=keep
        )
        try:
            evaluation.check_finite()
        except NonFiniteError as exc:
            raise NonFiniteError(f"condition {name!r}: {exc}") from None
        summary = evaluation.summary()
        if agent_key is not None:
            mine = summary[agent_key]["returns"]
            summary[agent_key]["p_beats"] = {
                other: paired_win_probability(mine, entry["returns"])
                for other, entry in summary.items()
                if other not in (agent_key, "optimal")
            }
        cond_plant = plant_of(env)
        summary["optimal"]["label"] = cond_plant.optimum_label(env)
        conditions[name] = {
            "params": own,
            "env_params": params,
            "optimal_is_exact": cond_plant.optimum_is_exact(env),
            "optimal_label": cond_plant.optimum_label(env),
            "optimal_note": cond_plant.optimum_note(env),
            "policies": summary,
        }
        if keep:
            trajectories[name] = {
                "trajectories": {n: r.trajectory for n, r in evaluation.results.items()},
                "alive": {n: r.alive for n, r in evaluation.results.items()},
            }
            cond_envs[name] = env
    lead = agent_key or next(iter(plant.tuned_baselines), plant.reference)
    first = next(iter(conditions.values()))["policies"]
    compared = [n for n in dict.fromkeys([lead, *plant.tuned_baselines]) if n in first]
    results: dict[str, Any] = {
        "env": train_env.name,
        "algo": None if agent is None else agent.name,
        "agent": agent_key,
        "lead": lead,
        "compared": compared,
        "seed": run_seed,
        "checkpoint": None if agent is None else str(resolve_checkpoint(cfg.checkpoint)),
        "conditions_name": cfg.conditions.get("name") or None,
        "train_env_params": trained,
        "plant": plant.describe(),
        "eval": {"episodes": int(cfg.eval.episodes), "seed": int(cfg.eval.seed)},
        "reference": plant.reference,
        "conditions": conditions,
    }
    scores = {n: c["policies"].get(lead, {}).get("score") for n, c in conditions.items()}
    finite = {n: v for n, v in scores.items() if v is not None}
    results["worst_condition"] = min(finite, key=finite.get) if finite else None
    table = conditions_table(results)
    who = f"`{agent_key}` (trained on env={train_env.name})" if agent_key else "the baselines"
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
    if trajectories:
        order = [n for n in (cfg.conditions.get("figure") or []) if n in trajectories]
        written = plant.plot_conditions(
            {n: cond_envs[n] for n in order},
            {n: trajectories[n]["trajectories"] for n in order},
            {n: trajectories[n]["alive"] for n in order},
            out_dir / "conditions.png",
            lead=lead,
        )
        results["plots"] = [Path(p).name for p in written]
    atomic_write(out_dir / "comparison.md", title + note + table)
    write_json(out_dir / "results.json", results)
    print(table, end="")
    for line in notes:
        print(line.replace("**", ""))
    print(f"results written to {out_dir}")
    return results


# ---------------------------------------------------------------------------------- the command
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


def validate(cfg) -> None:
    """Raise ``ConfigError`` for evaluation settings that cannot work (before any work starts)."""
    from rl4eng.config import EvaluateConfig, validate_config

    validate_config(cfg, EvaluateConfig)
    if cfg.checkpoint is None:
        env = build_env(cfg.env, batch_size=1)  # a bad env parameter fails here, with its message
    else:
        # A missing, corrupt, unsafe or hand-edited checkpoint is refused here, in one line,
        # before any run folder is made.
        payload = load_checkpoint(cfg.checkpoint)
        with checkpoint_in_use(resolve_checkpoint(cfg.checkpoint)):
            run_cfg = payload["config"]
            int(run_cfg["seed"]), int(run_cfg["tune_seed"]), int(payload["train"]["frames"])
            env = build_env(_judged_envs(cfg, payload)[2], batch_size=1)
    check_start(env, figure_options(cfg)["start"])
    if cfg.get("conditions") is not None:
        from omegaconf import OmegaConf

        base = (
            OmegaConf.to_container(cfg.env, resolve=True)
            if cfg.checkpoint is None
            else _judged_envs(cfg, load_checkpoint(cfg.checkpoint))[2]
        )
        for name, (_, params) in _condition_envs(cfg.conditions, base).items():
            try:
                build_env(params, batch_size=1)
            except ConfigError as exc:
                raise ConfigError(f"condition {name!r}: {exc}") from None


def prepare_checkpoint(args: list[str]) -> list[str]:
    """``rl4eng.evaluate checkpoint=PATH``: the command line Hydra runs.

    A ``hydra.run.dir`` that holds a run is refused (the evaluation would overwrite its
    ``results.json`` and ``comparison.md``). The plant is the checkpoint's: ``env=`` is added (``env.<param>=...`` overrides then compose
    against that plant), and must name it if given. The run folder is named after the agent's
    plant and algorithm, ``outputs/evaluate/<env>_<algo>/<date>_<time>``, unless given.
    """
    from rl4eng.run.folder import refuse_a_used_folder

    # A folder holding a run (or another evaluation) is refused: its results would be replaced.
    refuse_a_used_folder(args, command="evaluate")
    overrides = [a for a in args if not a.startswith("-") and "=" in a]

    def values(key: str) -> list[str]:
        return [o.split("=", 1)[1] for o in overrides if o.split("=", 1)[0].lstrip("+~") == key]

    given = values("checkpoint")
    if not given or given[-1] in ("", "null", "None"):
        return args
    payload = load_checkpoint(given[-1])
    name, algo = payload["env_config"]["name"], payload["config"]["algo"]["name"]
    asked = values("env")
    if asked and asked[-1] != name:
        raise ConfigError(
            f"checkpoint={given[-1]} is an agent of env={name}, but env={asked[-1]} names another "
            f"plant: drop env=... (change the plant with env.<param>=... overrides instead)"
        )
    renamed = values("env.name")
    if renamed and renamed[-1] != name:
        # env.name=... would judge the agent on another plant's env with this plant's parameters.
        raise ConfigError(
            f"checkpoint={given[-1]} is a {name} agent (env={name}), but env.name={renamed[-1]} "
            f"names another plant: drop env.name=... (a saved agent is judged on its own plant; "
            f"change it with env.<param>=... overrides)"
        )
    extra = [] if asked else [f"env={name}"]
    if not values("hydra.run.dir"):
        extra.append(f"hydra.run.dir=outputs/evaluate/{name}_{algo}/${{now:%Y-%m-%d_%H-%M-%S}}")
    return [*args, *extra]


def unpinned_data(plant: Plant, params: Mapping[str, Any]) -> dict[str, Any]:
    """``plant``'s data parameters (:attr:`Plant.data_params`) of ``params``, unset: the env
    then reads its data as it is now, and records what it read."""
    return {k: None for k in plant.data_params if k in params}


def _judged_envs(cfg, payload: Mapping[str, Any]) -> tuple[Any, dict, dict]:
    """The saved agent, the training plant's env config and the judged one (``env.*`` on top)."""
    from omegaconf import OmegaConf

    from rl4eng.agents import build_agent
    from rl4eng.cli import task_overrides

    trained = dict(payload["env_config"])
    plant = get_plant(trained["name"])
    # The plant the run's own final table judged (a plant with data splits: its test split),
    # with the command line's env.* overrides on top. Its data is read as it is now (the
    # recorded hash, unless given, is not checked but compared: env_changed names a change).
    judged = plant.eval_params(dict(trained), "final")
    judged.update(unpinned_data(plant, trained))
    for override in task_overrides():
        key = override.split("=", 1)[0].lstrip("+~")
        if key.startswith("env."):
            param = key.removeprefix("env.")
            value = OmegaConf.select(cfg.env, param)
            judged[param] = OmegaConf.to_container(value) if OmegaConf.is_config(value) else value
    run_cfg = OmegaConf.create(payload["config"])
    agent, _ = build_agent(
        run_cfg, OmegaConf.create({**trained, **unpinned_data(plant, trained)}), device=cfg.device
    )
    restore_agent(agent, payload)
    trained_env = build_env({**trained, **unpinned_data(plant, trained)}, batch_size=1)
    judged_env = build_env(judged, batch_size=1)
    judged.update({k: judged_env.params.get(k) for k in plant.data_params if k in trained})
    reads = tuple(agent.eval_policy.in_keys)
    problem = plant_of(trained_env).variant_error(trained_env, judged_env, reads=reads)
    if problem is not None:
        changes = plant_changes(trained, judged)
        raise ConfigError(
            f"the agent of checkpoint={cfg.checkpoint} cannot act on this plant: {problem} "
            f"(changed: {', '.join(changes)}); change only parameters that keep what the agent "
            "observes and does"
        )
    return agent, trained, judged


def evaluate_checkpoint(cfg, out_dir: Path) -> float | None:
    """``python -m rl4eng.evaluate checkpoint=PATH [env.<param>=...]``: a saved agent judged.

    The agent is rebuilt as it was trained and judged on the checkpoint's plant, or on the plant
    the ``env.*`` overrides make of it, beside the baselines and the optimum of the judged plant.
    """
    payload = load_checkpoint(cfg.checkpoint, map_location=cfg.device)
    agent, trained, judged = _judged_envs(cfg, payload)
    run_cfg = payload["config"]
    plant = get_plant(trained["name"])
    changed = plant_changes(plant.eval_params(dict(trained), "final"), judged)
    eval_env = build_env(judged, batch_size=1, device=cfg.device)
    # The training plant on its data as it is now (edited data: the frozen baselines are tuned
    # on the new data with the training settings).
    unpinned = {**trained, **unpinned_data(plant, trained)}
    trained_env = build_env(unpinned, batch_size=1, device=cfg.device) if changed else None
    policies = reference_policies(eval_env, tune_seed=run_cfg["tune_seed"], trained_on=trained_env)
    name = agent_result_name(agent.name, trained)
    policies[name] = agent.eval_policy
    evaluation = evaluate(
        policies, eval_env, cfg.eval.episodes, cfg.eval.seed, keep_trajectories=cfg.eval.plots
    )
    header = {
        "env": eval_env.name,
        "algo": name,
        "seed": int(run_cfg["seed"]),
        "checkpoint": str(resolve_checkpoint(cfg.checkpoint)),
        "train": {"frames": int(payload["train"]["frames"])},
        "train_env_params": trained,
        "env_params": judged,
        "env_changed": changed,
    }
    results = write_outputs(
        out_dir, eval_env, evaluation, header, policies=policies, **figure_options(cfg)
    )
    print(comparison_table(plant_of(eval_env), results["policies"]))
    if results["optimal_note"]:
        print(results["optimal_note"].replace("**", ""))
    if changed:
        print(changed_plant_line(changed).replace("**", ""))
    print(f"results written to {out_dir}")
    return results["policies"][name]["score"]


def main() -> None:
    """Entry point of ``python -m rl4eng.evaluate``."""
    from rl4eng.cli import register_preparer, register_validator, run_hydra

    register_validator("evaluate", validate)
    register_preparer("evaluate", prepare_checkpoint)
    run_hydra(_evaluate_job, config_name="evaluate")


def _evaluate_job(cfg) -> float | None:
    import contextlib

    from rl4eng.cli import run_dir
    from rl4eng.run.folder import FolderClaim, claim_folder

    out_dir = run_dir()
    with contextlib.ExitStack() as stack:
        # The folder is this evaluation's alone: never a run's (checked again under the lock:
        # the command line may not name it in advance), never written by two processes.
        claim_folder(out_dir, stack, FolderClaim(), resuming=False, command="evaluate")
        return _evaluate(cfg, out_dir)


def _evaluate(cfg, out_dir: Path) -> float | None:
    from omegaconf import OmegaConf

    torch.set_num_threads(cfg.threads)
    if cfg.get("conditions") is not None:
        results = evaluate_conditions(cfg, out_dir)
        agent = results["agent"]
        worst = results["worst_condition"]
        if agent is None or worst is None:
            return None
        return results["conditions"][worst]["policies"][agent]["score"]
    if cfg.checkpoint is not None:
        return evaluate_checkpoint(cfg, out_dir)
    env = build_env(cfg.env, batch_size=1, device=cfg.device)
    policies = reference_policies(env, tune_seed=cfg.tune_seed)
    evaluation = evaluate(
        policies, env, cfg.eval.episodes, cfg.eval.seed, keep_trajectories=cfg.eval.plots
    )
    params = OmegaConf.to_container(cfg.env, resolve=True)
    params.update({k: env.params.get(k) for k in plant_of(env).data_params})  # what was read
    header = {"env": env.name, "algo": None, "seed": None, "env_params": params}
    results = write_outputs(
        out_dir, env, evaluation, header, policies=policies, **figure_options(cfg)
    )
    print(comparison_table(plant_of(env), results["policies"]))
    print(f"results written to {out_dir}")
    return None


if __name__ == "__main__":
    main()
