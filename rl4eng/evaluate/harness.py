"""The paired evaluation harness: every policy from the same starts, against the exact optimum.

``evaluate(policies, env)`` runs each policy on the same ``episodes`` initial states (the env is
re-seeded with the same evaluation stream before each policy, so the starts, and any noise, are
identical: *common random numbers*), and returns per-episode returns and engineering metrics with
bootstrap confidence intervals. Differences between policies are therefore paired, which the
chapter's own RL-vs-PID comparison was not (its ``run_episode_and_record`` re-drew the start it
meant to fix).

``score = (R - R_ref) / (R_opt - R_ref)`` puts every result on one scale: 0 is the reference
baseline (PID for the tank, hold for the battery, random for the grid world), 1 the exact optimum.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from rl4eng.errors import NonFiniteError
from rl4eng.plants import EngineeringEnv, get_plant, plant_of
from rl4eng.seeding import derive_seed
from rl4eng.stats import bootstrap_ci, score

__all__ = [
    "Evaluation",
    "PolicyResult",
    "agent_result_name",
    "evaluate",
    "reference_policies",
    "rollout_episodes",
    "score_against",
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
            env's reference baseline and ``"optimal"`` to get scores. An object listed under
            two names is evaluated once (its result serves both).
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
    evaluated: dict[int, str] = {}
    for name, policy in policies.items():
        if id(policy) in evaluated:
            # One object under two names (a plant's best baseline is its ``optimal``): its
            # episodes from these starts are the ones already run.
            evaluation.results[name] = evaluation.results[evaluated[id(policy)]]
            continue
        evaluated[id(policy)] = name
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


def agent_result_name(algo: str, trained: Mapping[str, Any]) -> str:
    """The name of an agent in the results: ``<algo>``, or ``<algo>_oracle`` for an agent that
    observed the plant's hidden parameters (``env.oracle_observation``), an oracle too."""
    return f"{algo}_oracle" if trained.get("oracle_observation") else algo
