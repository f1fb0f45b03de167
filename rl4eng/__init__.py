"""rl4eng: reinforcement learning on engineering control problems, with TorchRL.

Can RL beat my PID, my rule, and how close to optimal does it get? Every result here is measured
against classical baselines and against the exact optimum (dynamic programming), on the same
evaluation starts.
"""

__version__ = "0.1.0"

try:
    import gymnasium as _gymnasium  # noqa: F401
except ImportError:  # no sb3 extra: everything but the Gymnasium API works without it
    pass
else:
    # gymnasium.make("rl4eng/TankLevel-v0", ...) works after `import rl4eng`. Registering imports
    # gymnasium only; torch and the envs load at the first gymnasium.make. The ids are the
    # built-in plants' declared `gym_id`s, written here so that importing rl4eng stays light
    # (tests/test_gym.py checks they agree); a plant registered later registers its own id.
    from rl4eng.gym_ids import register_gym_id as _register_gym_id

    for _id, _plant in (
        ("rl4eng/TankLevel-v0", "tank"),
        ("rl4eng/TankVarying-v0", "tank_varying"),
        ("rl4eng/Battery-v0", "battery"),
        ("rl4eng/BatteryMarket-v0", "battery_market"),
        ("rl4eng/GridWorld-v0", "gridworld"),
    ):
        _register_gym_id(_id, _plant)
