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

writes ``results.json``, ``comparison.md`` and the plots into the run folder.
"""

from __future__ import annotations

if __name__ == "__main__":  # the command: before the 3 s of imports, Ctrl-C exits in one line
    from rl4eng._startup import exit_quietly_on_interrupt

    exit_quietly_on_interrupt()

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from rl4eng.envs import EngineeringEnv
from rl4eng.seeding import derive_seed
from rl4eng.stats import bootstrap_ci

__all__ = [
    "Evaluation",
    "PolicyResult",
    "evaluate",
    "reference_policies",
    "rollout_episodes",
    "write_json",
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
        if abs(opt - ref) < 1e-12:
            return None
        return (float(np.mean(np.asarray(returns, dtype=np.float64))) - ref) / (opt - ref)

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
                "score": None,
                "score_ci95": None,
            }
            if have_score and abs(opt.mean() - ref.mean()) > 1e-12:
                entry["score"] = self.score(returns)

                def _score(r, rr, ro):
                    return (r.mean(-1) - rr.mean(-1)) / (ro.mean(-1) - rr.mean(-1))

                # Paired bootstrap: the same resampled starts for the policy, reference and optimum.
                if name in (self.reference, "optimal"):
                    entry["score_ci95"] = [entry["score"], entry["score"]]
                else:
                    entry["score_ci95"] = list(bootstrap_ci((returns, ref, opt), _score))
            metrics = {k: v.double().numpy() for k, v in res.metrics.items()}
            entry["metrics"] = {k: float(v.mean()) for k, v in metrics.items()}
            entry["metrics_ci95"] = {k: list(bootstrap_ci(v)) for k, v in metrics.items()}
            entry["returns"] = [float(r) for r in returns]
            out[name] = entry
        if "hold" in out and self.env_name == "battery":
            _battery_savings(out)
        return out


def _battery_savings(summary: dict[str, dict[str, Any]]) -> None:
    """Add battery savings vs hold and the share of the optimal savings captured."""
    hold_cost = summary["hold"]["metrics"]["daily_cost"]
    optimal = summary.get("optimal")
    best = hold_cost - optimal["metrics"]["daily_cost"] if optimal else None
    for entry in summary.values():
        savings = hold_cost - entry["metrics"]["daily_cost"]
        entry["metrics"]["savings_vs_hold"] = savings
        if best is not None and best > 1e-12:
            entry["metrics"]["optimal_savings_share"] = savings / best


def rollout_episodes(
    env: EngineeringEnv, policy, *, seed: int
) -> tuple[TensorDictBase, torch.Tensor]:
    """Run one episode per plant of ``env`` with ``policy``, from the starts of ``seed``.

    The env is re-seeded and reset, then stepped ``env.max_steps`` times without auto-reset. A
    plant that finishes early keeps stepping; ``alive`` masks those steps out.

    Returns:
        ``(trajectory, alive)``: the stacked transitions, shape ``(*batch, max_steps)``, and the
        boolean mask of the transitions inside the first episode.
    """
    env.set_seed(seed)
    td = env.reset()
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
    keep_trajectories: bool = False,
) -> Evaluation:
    """Evaluate ``policies`` on the same ``episodes`` starts of ``env``'s plant.

    Args:
        policies: name -> policy (a TensorDict module that writes ``"action"``). Include the
            env's reference baseline and ``"optimal"`` to get scores.
        env: any env of the plant; its parameters are reused with ``episodes`` plants.
        episodes: number of evaluation starts.
        seed: evaluation seed; the starts come from the stream ``derive_seed(seed, "eval")``.
        keep_trajectories: keep the stacked trajectories (for plots).
    """
    if episodes <= 0:
        raise ValueError(f"episodes={episodes} is invalid: it must be > 0")
    eval_env = env.with_batch(episodes, seed=0)
    stream = derive_seed(seed, "eval")
    evaluation = Evaluation(env.name, episodes, seed, env.reference_policy)
    for name, policy in policies.items():
        # A policy with its own random stream (the random baseline) restarts it, so that every
        # evaluation of it is reproducible and paired, however often it was evaluated before.
        if callable(getattr(policy, "reset_seed", None)):
            policy.reset_seed()
        try:
            trajectory, alive = rollout_episodes(eval_env, policy, seed=stream)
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


def optimum_is_exact(env: EngineeringEnv) -> bool:
    """False when ``env`` is stochastic and ``"optimal"`` is the DP of its noise-free plant."""
    return not getattr(env, "stochastic", False)


def reference_policies(env: EngineeringEnv, *, tune_seed: int = 12345) -> dict[str, Any]:
    """Every baseline of ``env``'s plant and its optimum, by their result names.

    The dynamic programme solves the deterministic plant. With measurement noise or a
    disturbance switched on, ``"optimal"`` is the DP policy of the *noise-free* plant run on the
    noisy one (certainty equivalence): a strong controller, no longer a bound, so a learner may
    score above 1. :func:`optimum_is_exact` tells which, and the written results say so.
    """
    from rl4eng.baselines import make_baselines
    from rl4eng.optimal import make_optimal

    policies = dict(make_baselines(env, tune_seed=derive_seed(tune_seed, "tune") % (2**31)))
    if optimum_is_exact(env):
        policies["optimal"] = make_optimal(env)
    else:
        # Convention: the noise parameters of a plant are the ones named *_std.
        nominal = {k: (0.0 if k.endswith("_std") else v) for k, v in env.params.items()}
        policies["optimal"] = make_optimal(type(env)(**nominal, batch_size=env.batch_size))
    return policies


# ---------------------------------------------------------------------------------- writing results
def write_json(path: str | Path, data: Any) -> None:
    """Write ``data`` as JSON atomically, with the umask's mode (see :mod:`rl4eng.io`)."""
    from rl4eng import io

    io.write_json(path, data)


def _json_default(value: Any) -> Any:
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, torch.Tensor):
        return value.tolist()
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


#: the metric columns of comparison.md, per env: (key, header, format).
TABLE_METRICS: dict[str, list[tuple[str, str, str]]] = {
    "tank": [
        ("mse", "MSE (m²)", "{:.4f}"),
        ("iae", "IAE (m·s)", "{:.2f}"),
        ("overshoot", "overshoot (m)", "{:.3f}"),
        ("settling_time", "settling (s)", "{:.1f}"),
        ("inflow_total_variation", "inflow TV (m³/s)", "{:.2f}"),
    ],
    "battery": [
        ("daily_cost", "daily cost ($)", "{:.4f}"),
        ("savings_vs_hold", "savings vs hold ($)", "{:.4f}"),
        ("optimal_savings_share", "share of optimal savings", "{:.1%}"),
        ("energy_throughput", "throughput (kWh)", "{:.1f}"),
    ],
    "gridworld": [
        ("success", "success", "{:.0%}"),
        ("pit", "pit", "{:.0%}"),
        ("steps", "steps", "{:.1f}"),
    ],
}


def comparison_table(env_name: str, summary: Mapping[str, Mapping[str, Any]]) -> str:
    """Markdown table of a results summary, best score first."""
    columns = TABLE_METRICS.get(env_name, [])
    header = ["policy", "return (95% CI)", "score (95% CI)"] + [c[1] for c in columns]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]

    def order(item):
        score = item[1].get("score")
        return -(score if score is not None else item[1]["return_mean"])

    for name, entry in sorted(summary.items(), key=order):
        lo, hi = entry["return_ci95"]
        row = [f"`{name}`", f"{entry['return_mean']:.3f} [{lo:.3f}, {hi:.3f}]"]
        score = entry.get("score")
        if score is None:
            row.append("–")
        else:
            slo, shi = entry["score_ci95"]
            row.append(f"{score:.3f} [{slo:.3f}, {shi:.3f}]")
        for key, _, fmt in columns:
            value = entry["metrics"].get(key)
            row.append("–" if value is None or not math.isfinite(value) else fmt.format(value))
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def write_outputs(
    out_dir: str | Path,
    env: EngineeringEnv,
    evaluation: Evaluation,
    header: Mapping[str, Any],
    *,
    policies: Mapping[str, Any] | None = None,
    plots: bool = True,
) -> dict[str, Any]:
    """Write ``results.json``, ``comparison.md`` and the plots of an evaluation into ``out_dir``.

    ``results.json`` is written last and atomically: its presence means the run finished.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = evaluation.summary()
    results = dict(header)
    results["eval"] = {"episodes": evaluation.episodes, "seed": evaluation.seed}
    results["reference"] = evaluation.reference
    results["optimal_is_exact"] = optimum_is_exact(env)
    results["policies"] = summary
    table = comparison_table(env.name, summary)
    title = f"# {env.name}: paired comparison on {evaluation.episodes} evaluation starts\n\n"
    note = (
        f"Score: 0 = `{evaluation.reference}`, 1 = `optimal` (dynamic programming). "
        "Intervals: 95% bootstrap over the shared starts.\n\n"
    )
    if not optimum_is_exact(env):
        note += (
            "**The plant is stochastic**: `optimal` is the DP policy of the noise-free plant, run on "
            "the noisy one and reading the true state: a strong controller but not a bound; scores "
            "above 1 are possible.\n\n"
        )
    (out_dir / "comparison.md").write_text(title + note + table)
    if plots:
        from rl4eng import plots as plotting

        trajectories = {
            n: r.trajectory for n, r in evaluation.results.items() if r.trajectory is not None
        }
        alive = {n: r.alive for n, r in evaluation.results.items() if r.alive is not None}
        written = plotting.plot_trajectories(
            env.with_batch(1), trajectories, alive, out_dir, policies=policies
        )
        results["plots"] = [Path(p).name for p in written]
    write_json(out_dir / "results.json", results)
    return results


def validate(cfg) -> None:
    """Raise ``ConfigError`` for evaluation settings that cannot work (before any work starts)."""
    from rl4eng.cli import ConfigError, build_env

    for ok, key, value, rule in (
        (cfg.eval.episodes > 0, "eval.episodes", cfg.eval.episodes, "> 0"),
        (cfg.threads > 0, "threads", cfg.threads, "> 0"),
    ):
        if not ok:
            raise ConfigError(f"{key}={value} is invalid: it must be {rule}")
    if cfg.checkpoint is None:
        build_env(cfg.env, batch_size=1)  # a bad env parameter fails here, with its message


def main() -> None:
    """Entry point of ``python -m rl4eng.evaluate``."""
    from rl4eng.cli import register_validator, run_hydra

    register_validator("evaluate", validate)
    run_hydra(_evaluate_job, config_name="evaluate")


def _evaluate_job(cfg) -> float | None:
    from rl4eng.cli import build_env, run_dir

    out_dir = run_dir()
    torch.set_num_threads(cfg.threads)
    if cfg.checkpoint is not None:
        from rl4eng.checkpoint import evaluate_checkpoint

        return evaluate_checkpoint(cfg, out_dir)
    env = build_env(cfg.env, batch_size=1, device=cfg.device)
    policies = reference_policies(env, tune_seed=cfg.tune_seed)
    evaluation = evaluate(
        policies, env, cfg.eval.episodes, cfg.eval.seed, keep_trajectories=cfg.eval.plots
    )
    from omegaconf import OmegaConf

    header = {
        "env": env.name,
        "algo": None,
        "seed": None,
        "env_params": OmegaConf.to_container(cfg.env, resolve=True),
    }
    results = write_outputs(
        out_dir, env, evaluation, header, policies=policies, plots=cfg.eval.plots
    )
    print(comparison_table(env.name, results["policies"]))
    print(f"results written to {out_dir}")
    return None


if __name__ == "__main__":
    main()
