"""``python -m rl4eng.bench sb3``: Stable-Baselines3's agents in our paired comparison.

SB3's PPO learns the continuous tank and SB3's DQN the battery, through our Gymnasium envs
(``rl4eng/TankLevel-v0``, ``rl4eng/Battery-v0``, the same plants as the TorchRL envs). Each
trained model is wrapped as a TensorDict policy (:class:`SB3Policy`) and evaluated by our harness
on the standard evaluation starts (200 episodes, seed ``rl4eng.config.EVAL_SEED``) beside every
baseline and the exact optimum. Each run folder gets the ``results.json`` of ``rl4eng.train``
(algo ``sb3_ppo`` / ``sb3_dqn``), so ``python -m rl4eng.report`` tables SB3 beside our agents::

    python -m rl4eng.bench sb3                           # both agents, seed 0, default budgets
    python -m rl4eng.bench sb3 --seeds 0 1 2 --out outputs/bench_sb3/five
    python -m rl4eng.bench sb3 --agents sb3_dqn --timesteps 256 --episodes 20 --no-plots  # smoke

Budgets and hyperparameters are in :data:`AGENTS`. PPO uses the chapter's settings. DQN's are SB3's
defaults except where they do not fit a 24-step day and a 50,000-step budget (SB3's default
target update every 10,000 steps and 1,000,000-transition buffer are sized for Atari); the changed
values follow rl4eng's own DQN (learning rate 1e-3, 1,000 steps before learning, epsilon decayed
over the first 20,000 steps).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase

from rl4eng.config import EVAL_SEED
from rl4eng.evaluate import (
    Evaluation,
    comparison_table,
    evaluate,
    reference_policies,
    score_against,
    write_outputs,
)
from rl4eng.io import atomic_write
from rl4eng.plants import EngineeringEnv, make_env, plant_of
from rl4eng.policy import FixedPolicy

__all__ = ["AGENTS", "SB3Agent", "SB3Policy", "main", "run_agent", "train_agent"]

_INSTALL = "install the extra with `pip install -e '.[sb3]'`"

#: episodes of each periodic evaluation during training (as ``rl4eng.train``'s default).
PERIODIC_EPISODES = 50


@dataclasses.dataclass(frozen=True)
class SB3Agent:
    """One SB3 algorithm on one plant, with its budget and hyperparameters.

    Attributes:
        algo: result name (``"sb3_ppo"``), the ``algo`` of ``results.json``.
        gym_id: the Gymnasium id it trains on.
        sb3_class: name of the Stable-Baselines3 class (``"PPO"``, ``"DQN"``).
        timesteps: default training budget (env steps).
        hyperparameters: keyword arguments of the SB3 class (besides policy, env and seed).
        env_params: physical parameters of the plant (``gymnasium.make`` keywords).
    """

    algo: str
    gym_id: str
    sb3_class: str
    timesteps: int
    hyperparameters: Mapping[str, Any]
    env_params: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def plant(self) -> str:
        """The rl4eng plant name of :attr:`gym_id`."""
        from rl4eng.gym_ids import GYM_IDS

        return GYM_IDS[self.gym_id]


#: the agents of the benchmark, by result name.
AGENTS: dict[str, SB3Agent] = {
    # The chapter's PPO on the continuous tank (section "Libraries: Gymnasium + Stable-Baselines3").
    "sb3_ppo": SB3Agent(
        algo="sb3_ppo",
        gym_id="rl4eng/TankLevel-v0",
        sb3_class="PPO",
        timesteps=50_000,
        hyperparameters={
            "policy": "MlpPolicy",
            "learning_rate": 3e-4,
            "n_steps": 1024,
            "batch_size": 64,
            "n_epochs": 10,
            "gamma": 0.99,
        },
        env_params={"action_mode": "continuous"},
    ),
    # DQN on the battery: 50,000 steps = 2,083 days, about a minute on 2 cores.
    "sb3_dqn": SB3Agent(
        algo="sb3_dqn",
        gym_id="rl4eng/Battery-v0",
        sb3_class="DQN",
        timesteps=50_000,
        hyperparameters={
            "policy": "MlpPolicy",  # SB3's default net: 2 x 64 ReLU
            "learning_rate": 1e-3,  # SB3: 1e-4
            "buffer_size": 50_000,  # SB3: 1,000,000; the whole budget fits
            "learning_starts": 1_000,  # SB3: 100
            "batch_size": 64,  # SB3: 32
            "gamma": 0.99,
            "train_freq": 4,
            "gradient_steps": 1,
            "target_update_interval": 500,  # SB3: 10,000 (only 5 updates in the budget)
            "exploration_fraction": 0.4,  # SB3: 0.1; epsilon 1 -> 0.05 over 20,000 steps
            "exploration_final_eps": 0.05,
        },
    ),
}


def _sb3():
    """The ``stable_baselines3`` module, or an ImportError that names the extra to install."""
    try:
        import gymnasium  # noqa: F401
        import stable_baselines3
    except ImportError as exc:
        raise ImportError(f"the sb3 benchmark needs {exc.name}: {_INSTALL}") from None
    return stable_baselines3


class SB3Policy(FixedPolicy):
    """A trained Stable-Baselines3 model as an rl4eng TensorDict policy.

    Reads ``"observation"`` (any batch shape), calls ``model.predict(obs, deterministic=True)``
    once on the whole batch, and writes ``"action"`` in the env's format (float ``(*batch, 1)``
    for a Box action, int64 ``(*batch,)`` for a Discrete one). The observation is the same
    vector the Gymnasium env gave the model in training, since both come from the same env class.

    Args:
        model: a trained SB3 model (``PPO``, ``DQN``, ...) of an rl4eng Gymnasium env.
        deterministic: passed to ``model.predict``.
    """

    def __init__(self, model: Any, *, deterministic: bool = True) -> None:
        super().__init__(["observation"])
        from gymnasium import spaces

        space = model.action_space
        if not isinstance(space, (spaces.Box, spaces.Discrete)):
            raise TypeError(
                f"SB3Policy supports Box and Discrete action spaces, not {type(space).__name__}"
            )
        self.model = model
        self.deterministic = deterministic
        self.discrete = isinstance(space, spaces.Discrete)

    def act(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The model's action for every plant of ``tensordict``."""
        obs = tensordict.get("observation")
        batch = obs.shape[:-1]
        flat = obs.reshape(-1, obs.shape[-1]).cpu().numpy().astype(np.float32)
        action, _ = self.model.predict(flat, deterministic=self.deterministic)
        action = torch.as_tensor(np.asarray(action), device=obs.device)
        if self.discrete:
            return action.long().reshape(batch)
        return action.float().reshape(*batch, 1)


@contextlib.contextmanager
def _torch_threads(n: int) -> Iterator[None]:
    # SB3's 64-unit MLPs run faster on one thread than on two contended ones (and leave the
    # machine's second core to others); restored afterwards so callers are not affected.
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def train_agent(
    agent: SB3Agent,
    seed: int,
    *,
    timesteps: int | None = None,
    eval_env: EngineeringEnv | None = None,
    eval_interval: int = 10_000,
    eval_seed: int = EVAL_SEED,
    periodic_episodes: int = PERIODIC_EPISODES,
) -> tuple[Any, dict[str, Any], list[dict[str, Any]]]:
    """Train ``agent`` with SB3 on its Gymnasium env, seeded by SB3's ``seed=`` argument.

    Args:
        agent: what to train (see :data:`AGENTS`).
        seed: SB3's ``seed`` (Python, NumPy, torch, action space and the env's first reset).
        timesteps: budget override (``None``: ``agent.timesteps``).
        eval_env: a TorchRL env of the plant for the periodic evaluation (``None``: none).
        eval_interval: env steps between periodic evaluations (0: only at the end).
        eval_seed: seed of the evaluation starts.
        periodic_episodes: episodes of each periodic evaluation.

    Returns:
        ``(model, train, history)``: the trained model; ``{"frames", "wall_s", "fps",
        "episodes"}`` (wall time of ``model.learn``, periodic evaluations included, as in
        ``rl4eng.train``); the periodic evaluations ``[{"frames", "eval_return"}, ...]``.
    """
    import gymnasium

    sb3 = _sb3()
    total = agent.timesteps if timesteps is None else int(timesteps)
    if total <= 0:
        raise ValueError(f"timesteps={total} is invalid: it must be > 0")
    env = gymnasium.make(agent.gym_id, **agent.env_params)
    hyper = dict(agent.hyperparameters)
    policy_name = hyper.pop("policy")
    model = getattr(sb3, agent.sb3_class)(
        policy_name, env, seed=int(seed), device="cpu", verbose=0, **hyper
    )
    # SB3's learn() otherwise configures a logger that makes an empty folder in the system temp
    # directory (tempdir/SB3-<date>) on every call, even with verbose=0 and nothing to write: a
    # logger of no outputs instead (this bench records its own history below).
    from stable_baselines3.common.logger import Logger

    model.set_logger(Logger(folder=None, output_formats=[]))
    history: list[dict[str, Any]] = []
    episodes = 0
    next_eval = eval_interval

    def periodic_eval() -> None:
        result = evaluate(
            {agent.algo: SB3Policy(model)},
            eval_env,
            periodic_episodes,
            eval_seed,
            stream="validation",
        ).results[agent.algo]
        history.append(
            {"frames": int(model.num_timesteps), "eval_return": float(result.returns.mean())}
        )

    def on_step(local_vars: dict[str, Any], _globals: dict[str, Any]) -> bool:
        # A plain callable is SB3's ConvertCallback: called after every env step.
        nonlocal episodes, next_eval
        episodes += int(np.sum(local_vars["dones"]))
        if eval_env is not None and eval_interval > 0 and model.num_timesteps >= next_eval:
            periodic_eval()
            next_eval += eval_interval
        return True

    start = time.perf_counter()
    with _torch_threads(1):
        if eval_env is not None:  # the untrained model: the learning curve starts at frame 0
            periodic_eval()
        model.learn(total_timesteps=total, callback=on_step)
        if eval_env is not None and (not history or history[-1]["frames"] != model.num_timesteps):
            periodic_eval()
    wall = time.perf_counter() - start
    env.close()
    frames = int(model.num_timesteps)
    train = {
        "frames": frames,
        "wall_s": wall,
        "fps": frames / max(wall, 1e-9),
        "episodes": episodes,
    }
    return model, train, history


def _evaluate_each(
    policies: Mapping[str, Any], env: EngineeringEnv, episodes: int, seed: int, keep: bool
) -> tuple[Evaluation, dict[str, float]]:
    # One evaluate call per policy, to time each; every call re-seeds the same evaluation stream,
    # so the result equals one joint call (same starts, same noise).
    merged: Evaluation | None = None
    seconds: dict[str, float] = {}
    for name, policy in policies.items():
        start = time.perf_counter()
        part = evaluate({name: policy}, env, episodes, seed, keep_trajectories=keep)
        seconds[name] = time.perf_counter() - start
        if merged is None:
            merged = part
        else:
            merged.results.update(part.results)
    assert merged is not None
    return merged, seconds


@dataclasses.dataclass
class _References:
    """Baselines and optimum of one plant, built and evaluated once for every seed."""

    policies: dict[str, Any]
    evaluation: Evaluation
    build_s: float
    eval_s: dict[str, float]
    periodic_episodes: int
    periodic_returns: dict[str, float]


def _references(env: EngineeringEnv, episodes: int, keep: bool) -> _References:
    start = time.perf_counter()
    policies = reference_policies(env)
    build_s = time.perf_counter() - start
    evaluation, eval_s = _evaluate_each(policies, env, episodes, EVAL_SEED, keep)
    # A smoke test with fewer evaluation episodes also shortens the periodic evaluations.
    periodic_episodes = min(PERIODIC_EPISODES, episodes)
    periodic = evaluate(policies, env, periodic_episodes, EVAL_SEED, stream="validation")
    returns = {n: float(r.returns.double().mean()) for n, r in periodic.results.items()}
    return _References(policies, evaluation, build_s, eval_s, periodic_episodes, returns)


def run_agent(
    agent: SB3Agent,
    seed: int,
    out_dir: str | Path,
    *,
    timesteps: int | None = None,
    episodes: int = 200,
    eval_interval: int = 10_000,
    plots: bool = True,
    references: _References | None = None,
) -> dict[str, Any]:
    """Train ``agent`` with ``seed`` and write its paired comparison into ``out_dir``.

    Writes ``results.json`` (the format of ``rl4eng.train``), ``comparison.md``, the plots and the
    SB3 model (``model.zip``, loadable with ``PPO.load``/``DQN.load``).

    Returns:
        The ``results.json`` content, plus ``"timing"``: seconds to build the references and to
        evaluate each policy.
    """
    out_dir = Path(out_dir)
    eval_env = make_env(agent.plant, batch_size=1, **agent.env_params)
    if references is None:
        references = _references(eval_env, episodes, plots)
    model, train, history = train_agent(
        agent,
        seed,
        timesteps=timesteps,
        eval_env=eval_env,
        eval_interval=eval_interval,
        periodic_episodes=references.periodic_episodes,
    )
    for point in history:
        score = score_against(
            point["eval_return"], references.periodic_returns, plant_of(eval_env).reference
        )
        if score is not None:
            point["eval_score"] = score

    policy = SB3Policy(model)
    start = time.perf_counter()
    mine = evaluate({agent.algo: policy}, eval_env, episodes, EVAL_SEED, keep_trajectories=plots)
    agent_eval_s = time.perf_counter() - start
    ref_eval = references.evaluation
    evaluation = Evaluation(
        ref_eval.env_name,
        ref_eval.episodes,
        ref_eval.seed,
        ref_eval.reference,
        results={**ref_eval.results, **mine.results},
    )
    policies = {**references.policies, agent.algo: policy}
    import stable_baselines3

    header = {
        "env": eval_env.name,
        "algo": agent.algo,
        "seed": int(seed),
        "env_params": {"name": eval_env.name, **_jsonable(eval_env.params)},
        "train": train,
        "history": history,
        "periodic_eval": {
            "episodes": references.periodic_episodes,
            "references": references.periodic_returns,
        },
        "sb3": {
            "class": agent.sb3_class,
            "version": stable_baselines3.__version__,
            "gym_id": agent.gym_id,
            "hyperparameters": dict(agent.hyperparameters),
            "total_timesteps": agent.timesteps if timesteps is None else int(timesteps),
            "seed": int(seed),
        },
        "timing": {
            "references_build_s": references.build_s,
            "eval_s": {**references.eval_s, agent.algo: agent_eval_s},
        },
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    model.save(out_dir / "model.zip")
    if plots and history:
        from rl4eng.plots import plot_learning_curve

        refs = references.periodic_returns
        plot_learning_curve(
            history,
            out_dir / "learning_curve.png",
            references=refs,
            reference=plant_of(eval_env).reference,
            name=agent.algo,
            title=f"{agent.algo} on {eval_env.name} (seed {seed}): periodic evaluation "
            f"on {references.periodic_episodes} starts",
        )
    results = write_outputs(out_dir, eval_env, evaluation, header, policies=policies, plots=plots)
    return results


def _jsonable(params: Mapping[str, Any]) -> dict[str, Any]:
    def convert(value: Any) -> Any:
        if isinstance(value, (tuple, list)):
            return [convert(v) for v in value]
        return value

    return {k: convert(v) for k, v in params.items()}


def side_by_side(results: Mapping[str, Any], env: EngineeringEnv) -> str:
    """The run's table, the one ``rl4eng.train`` prints: the SB3 agent, every baseline and the
    optimum, best score first, with 95% intervals and the plant's engineering metrics; then the
    agent's training time and the policies' evaluation times."""
    algo = results["algo"]
    timing = results["timing"]
    evals = ", ".join(f"{n} {s:.1f}" for n, s in timing["eval_s"].items())
    return (
        f"{results['env']}: {algo} (seed {results['seed']}, {results['train']['frames']:,} "
        f"steps) beside the baselines and the optimum, {results['eval']['episodes']} paired "
        "starts\n\n"
        + comparison_table(plant_of(env), results["policies"])
        + f"\n{algo} trained in {results['train']['wall_s']:.1f} s (model.learn, periodic "
        f"evaluations included); baselines tuned and optimum solved in "
        f"{timing['references_build_s']:.1f} s; evaluation s: {evals}.\n"
    )


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m rl4eng.bench sb3",
        description="Train Stable-Baselines3's PPO (tank) and DQN (battery) through rl4eng's "
        "Gymnasium envs and compare them with the baselines and the optimum on the standard "
        "evaluation starts.",
    )
    parser.add_argument(
        "--agents",
        nargs="+",
        choices=sorted(AGENTS),
        default=list(AGENTS),
        help="which SB3 agents to run (default: all)",
    )
    parser.add_argument("--seeds", nargs="+", type=int, default=[0], help="SB3 seeds (default: 0)")
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="root folder of the run folders (default: outputs/bench_sb3/<timestamp>)",
    )
    parser.add_argument(
        "--timesteps",
        type=int,
        default=None,
        help="training steps of every agent, overriding the budgets (e.g. 256 for a smoke test)",
    )
    parser.add_argument(
        "--episodes",
        type=int,
        default=200,
        help="evaluation episodes (default: 200, the standard set; fewer only for smoke tests)",
    )
    parser.add_argument(
        "--eval-interval",
        type=int,
        default=10_000,
        help="steps between periodic evaluations for the learning curve (0: only at the end)",
    )
    parser.add_argument(
        "--no-plots", action="store_true", help="skip the trajectory and learning curve plots"
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m rl4eng.bench sb3``; returns the exit status."""
    parser = _parser()
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    for flag, value, low in (
        ("--timesteps", args.timesteps, 1),
        ("--episodes", args.episodes, 1),
        ("--eval-interval", args.eval_interval, 0),
    ):
        if value is not None and value < low:
            parser.error(f"{flag}={value} is invalid: it must be >= {low}")
    try:
        _sb3()
    except ImportError as exc:
        print(f"rl4eng: error: {exc}", file=sys.stderr)
        return 2
    out_root = args.out or Path("outputs/bench_sb3") / datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
    plots = not args.no_plots
    tables = []
    bench_start = time.perf_counter()
    for name in args.agents:
        agent = AGENTS[name]
        env = make_env(agent.plant, batch_size=1, **agent.env_params)
        print(f"{name}: baselines and optimum of {env.name} ...", flush=True)
        references = _references(env, args.episodes, plots)
        for seed in args.seeds:
            steps = agent.timesteps if args.timesteps is None else args.timesteps
            print(
                f"{name}: training SB3 {agent.sb3_class} on {agent.gym_id}, seed {seed}, "
                f"{steps:,} steps ...",
                flush=True,
            )
            run_dir = out_root / f"{env.name}_{name}_seed{seed}"
            results = run_agent(
                agent,
                seed,
                run_dir,
                timesteps=args.timesteps,
                episodes=args.episodes,
                eval_interval=args.eval_interval,
                plots=plots,
                references=references,
            )
            table = side_by_side(results, env)
            tables.append(table)
            print()
            print(table)
            print(f"run folder: {run_dir}", flush=True)
    total = time.perf_counter() - bench_start
    summary = "# SB3 agents in the paired comparison\n\n" + "\n".join(tables)
    summary += f"\nwhole benchmark: {total:.1f} s\n"
    out_root.mkdir(parents=True, exist_ok=True)
    atomic_write(out_root / "summary.md", summary)
    print(f"whole benchmark: {total:.1f} s; summary: {out_root / 'summary.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
