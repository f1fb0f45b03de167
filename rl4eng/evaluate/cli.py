"""``python -m rl4eng.evaluate``: baselines (and a saved agent) against the exact optimum.

Command line (Hydra)::

    python -m rl4eng.evaluate env=tank                    # baselines vs optimum
    python -m rl4eng.evaluate checkpoint=outputs/.../checkpoint.pt   # a trained agent beside them
    python -m rl4eng.evaluate checkpoint=RUN conditions=tank_grid    # ... on a grid of conditions
    python -m rl4eng.evaluate checkpoint=SEEDS_RUN   # each seed of a seeds=[...] run, in one process

writes ``results.json``, ``comparison.md`` and the plots into the run folder (for a seeds run,
into its ``seed<s>/`` folders: the baselines, the optimum and their evaluation made once).
"""

from __future__ import annotations

from pathlib import Path

import torch

from rl4eng.errors import ConfigError
from rl4eng.evaluate.conditions import condition_envs, evaluate_conditions
from rl4eng.evaluate.harness import agent_result_name, evaluate, reference_policies
from rl4eng.evaluate.saved import judged_envs, unpinned_data
from rl4eng.evaluate.write import (
    changed_plant_line,
    check_start,
    comparison_table,
    figure_options,
    plant_changes,
    write_outputs,
)
from rl4eng.plants import build_env, get_plant, plant_of
from rl4eng.run import shared
from rl4eng.run.checkpoint import (
    checkpoint_in_use,
    load_checkpoint,
    resolve_checkpoint,
    seeds_checkpoints,
)

__all__ = [
    "check_start",
    "evaluate_checkpoint",
    "figure_options",
    "main",
    "prepare_checkpoint",
    "validate",
]


def validate(cfg) -> None:
    """Raise ``ConfigError`` for evaluation settings that cannot work (before any work starts)."""
    from rl4eng.config import EvaluateConfig, validate_config

    validate_config(cfg, EvaluateConfig)
    if cfg.checkpoint is None:
        env = build_env(cfg.env, batch_size=1)  # a bad env parameter fails here, with its message
    # A missing, corrupt, unsafe or hand-edited checkpoint (any seed's of a seeds run) is refused
    # here, in one line, before any run folder is made.
    for path in _checkpoints(cfg.checkpoint):
        payload = load_checkpoint(path)
        with checkpoint_in_use(resolve_checkpoint(path)):
            run_cfg = payload["config"]
            int(run_cfg["seed"]), int(run_cfg["tune_seed"]), int(payload["train"]["frames"])
            env = build_env(judged_envs(cfg, payload)[2], batch_size=1)
    check_start(env, figure_options(cfg)["start"])
    if cfg.get("conditions") is not None:
        from omegaconf import OmegaConf

        base = (
            OmegaConf.to_container(cfg.env, resolve=True)
            if cfg.checkpoint is None
            else judged_envs(cfg, load_checkpoint(_checkpoints(cfg.checkpoint)[0]))[2]
        )
        for name, (_, params) in condition_envs(cfg.conditions, base).items():
            try:
                build_env(params, batch_size=1)
            except ConfigError as exc:
                raise ConfigError(f"condition {name!r}: {exc}") from None


def _checkpoints(path: str | Path | None) -> list[Path | str]:
    """The checkpoints ``checkpoint=PATH`` names: none, one, or each seed's of a seeds run."""
    if path is None:
        return []
    return seeds_checkpoints(path) or [path]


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
    payload = load_checkpoint(_checkpoints(given[-1])[0])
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


def evaluate_checkpoint(cfg, out_dir: Path) -> float | None:
    """``python -m rl4eng.evaluate checkpoint=PATH [env.<param>=...]``: a saved agent judged.

    The agent is rebuilt as it was trained and judged on the checkpoint's plant, or on the plant
    the ``env.*`` overrides make of it, beside the baselines and the optimum of the judged plant.
    """
    payload = load_checkpoint(cfg.checkpoint, map_location=cfg.device)
    agent, trained, judged = judged_envs(cfg, payload)
    run_cfg = payload["config"]
    plant = get_plant(trained["name"])
    changed = plant_changes(plant.eval_params(dict(trained), "final"), judged)
    eval_env = build_env(judged, batch_size=1, device=cfg.device)
    # The training plant on its data as it is now (edited data: the frozen baselines are tuned
    # on the new data with the training settings).
    unpinned = {**trained, **unpinned_data(plant, trained)}
    trained_env = build_env(unpinned, batch_size=1, device=cfg.device) if changed else None
    name = agent_result_name(agent.name, trained)
    # The baselines' part once per process (the seeds of a seeds run judged one after another).
    evaluation, policies = shared.evaluate_with_references(
        {name: agent.eval_policy},
        eval_env,
        tune_seed=run_cfg["tune_seed"],
        trained_on=trained_env,
        episodes=cfg.eval.episodes,
        seed=cfg.eval.seed,
        keep_trajectories=cfg.eval.plots,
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
    edited = edited_plant_line(resolve_checkpoint(cfg.checkpoint), plant_of(eval_env))
    if edited:
        print(edited)
    print(f"results written to {out_dir}")
    return results["policies"][name]["score"]


def edited_plant_line(checkpoint: Path, plant) -> str | None:
    """A line when the plugin plant's file differs from the one the run was trained on.

    Read from the run's ``results.json`` (its provenance's ``plant_source``); ``None`` when the
    files agree, or when the run recorded none (a shipped plant, an unfinished run, or one
    written before rl4eng recorded it).
    """
    import json

    from rl4eng.provenance import plant_source

    try:
        record = json.loads((checkpoint.parent / "results.json").read_text())
    except (OSError, ValueError):
        return None
    then = (record.get("provenance") or {}).get("plant_source")
    now = plant_source(plant)
    if not then or not now or then.get("sha256") == now["sha256"]:
        return None
    return (
        f"note: {Path(now['file']).name} changed since this agent was trained (sha256 "
        f"{then['sha256'][:12]} then, {now['sha256'][:12]} now): it is judged on the plant as "
        "the file is now"
    )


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
        seeds = [] if cfg.checkpoint is None else seeds_checkpoints(cfg.checkpoint)
        if not seeds:
            return _evaluate(cfg, out_dir)
        scores = []
        for folder in seeds:  # the baselines' part of each evaluation is made once (shared)
            print(f"evaluate: {folder.name} of {cfg.checkpoint} into {out_dir / folder.name}")
            one = cfg.copy()
            one.checkpoint = str(folder)
            scores.append(_evaluate(one, out_dir / folder.name))
        known = [s for s in scores if s is not None]
        return sum(known) / len(known) if known else None  # a sweep's objective: their mean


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
