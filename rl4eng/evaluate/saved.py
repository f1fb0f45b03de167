"""A saved agent judged: rebuilt as it was trained, and the plant it is judged on."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from rl4eng.errors import ConfigError
from rl4eng.evaluate.write import plant_changes
from rl4eng.plants import Plant, build_env, get_plant, plant_of
from rl4eng.run.checkpoint import restore_agent

__all__ = ["judged_envs", "unpinned_data"]


def unpinned_data(plant: Plant, params: Mapping[str, Any]) -> dict[str, Any]:
    """``plant``'s data parameters (:attr:`Plant.data_params`) of ``params``, unset: the env
    then reads its data as it is now, and records what it read."""
    return {k: None for k in plant.data_params if k in params}


def judged_envs(cfg, payload: Mapping[str, Any]) -> tuple[Any, dict, dict]:
    """The saved agent, the training plant's env config and the judged one (``env.*`` on top).

    Args:
        cfg: the ``rl4eng.evaluate`` config (its ``checkpoint``, ``device`` and ``env``).
        payload: the checkpoint, as :func:`~rl4eng.run.checkpoint.load_checkpoint` read it.

    Returns:
        ``(agent, trained, judged)``: the agent rebuilt with its weights, the env config it was
        trained on, and the one it is judged on (the run's final evaluation plant with the
        command line's ``env.*`` overrides).

    Raises:
        ConfigError: the agent cannot act on the judged plant (it observes or does otherwise).
    """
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
