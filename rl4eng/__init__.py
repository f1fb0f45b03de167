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
    # built-in plants' declared `gym_id`s, read from their declarations' source (importing the
    # plants would load torch); a plant registered later registers its own id.
    from rl4eng.gym_ids import declared_gym_ids as _declared_gym_ids
    from rl4eng.gym_ids import register_gym_id as _register_gym_id

    for _id, _plant in _declared_gym_ids().items():
        _register_gym_id(_id, _plant)
