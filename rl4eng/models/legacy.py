"""A checkpoint's algorithm config from rl4eng 0.1.0, in today's layout (``algo.model``).

Up to rl4eng 0.1.0 the networks were chosen by flags on the algorithm (``algo.dueling``,
``algo.afterstate``, ``algo.afterstate_plan``, ``algo.feedforward`` ...). The same networks are
now models chosen by name, with the same weights under the same ``state_dict`` keys, so such a
checkpoint is read by translating its flags; an option removed since (no shipped config used it)
is refused in one line only where the run had switched it on.
"""

from __future__ import annotations

from typing import Any

from rl4eng.errors import ConfigError

__all__ = ["LEGACY_VERSION", "drop_alias_keys", "upgrade_algo_config"]

#: the last rl4eng whose algorithm configs carried the network flags.
LEGACY_VERSION = "0.1.0"

#: options removed since, with the value that meant "off" (a run with it is still read).
_REMOVED = {
    "afterstate_plan_correction": False,
    "obs_norm": False,
    "initial_action_std": 1.0,
    "state_independent_std": False,
    "reward_scale": 1.0,
}
# (``obs_norm`` and ``reward_scale`` are options again, with other meanings: the calibrated
# defaults of rl4eng/agents/normalize.py; 0.1.0's ``obs_norm=true`` standardised otherwise.)
#: the flags that chose a network, now ``algo.model`` and ``algo.model_kwargs``.
_FLAGS = (
    "dueling",
    "afterstate",
    "afterstate_segments",
    "afterstate_plan",
    "afterstate_plan_hours",
    "afterstate_plan_terminal_td",
    "feedforward",
    "error_gain_feedback",
    "corrective_gain",
)


def upgrade_algo_config(algo: dict[str, Any], *, source: str = "the checkpoint") -> dict[str, Any]:
    """``algo`` (plain data) with rl4eng 0.1.0's network flags as ``model`` and ``model_kwargs``.

    A config without them (today's) is returned as it is.

    Raises:
        ConfigError: the run used an option removed after rl4eng 0.1.0.
    """
    if "model" in algo or not any(key in algo for key in (*_FLAGS, *_REMOVED)):
        return algo
    for key, off in _REMOVED.items():
        if key in algo and algo[key] != off:
            raise ConfigError(
                f"{source} was trained with algo.{key}={algo[key]}, an option removed after "
                f"rl4eng {LEGACY_VERSION}: evaluate or resume it with rl4eng {LEGACY_VERSION}"
            )
    old = dict(algo)
    new = {key: value for key, value in old.items() if key not in (*_FLAGS, *_REMOVED)}
    model, settings = "mlp", {}
    if old.get("afterstate"):
        segments = int(old.get("afterstate_segments", 0))
        if old.get("afterstate_plan"):
            model = "afterstate_plan"
            settings = {
                "segments": segments,
                "hours": int(old.get("afterstate_plan_hours", 0)),
                "terminal_td": bool(old.get("afterstate_plan_terminal_td", False)),
            }
        else:
            model, settings = "afterstate", {"segments": segments}
    elif old.get("dueling"):
        model = "dueling"
    elif old.get("feedforward"):
        feedback = "free"
        if old.get("error_gain_feedback"):
            feedback = "corrective_gain" if old.get("corrective_gain") else "error_gain"
        model, settings = "feedforward", {"feedback": feedback}
    new["model"], new["model_kwargs"] = model, settings
    # What 0.1.0 did where today's defaults calibrate to the plant: the observation and the
    # rewards in the plant's units, and PPO's squashed Gaussian.
    new.update(obs_norm=False, reward_scale=float(old.get("reward_scale", 1.0)))
    if new.get("name") == "ppo":
        new["action_distribution"] = "tanh_normal"
    return new


def drop_alias_keys(state_dict, prefix, *args, **kwargs) -> None:
    """A ``load_state_dict`` pre-hook of DQN: checkpoints before the model registry held the
    network a second time, under the name of the plan model's terminal-value TD (its weights
    are those of ``eval_policy``); that copy is dropped."""
    for key in [k for k in state_dict if k.startswith(f"{prefix}terminal_network.")]:
        del state_dict[key]
