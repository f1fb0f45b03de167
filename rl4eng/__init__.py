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
    # gymnasium only; torch and the envs load at the first gymnasium.make.
    from rl4eng.gymnasium_env import register_envs as _register_envs

    _register_envs()
