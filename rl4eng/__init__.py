"""rl4eng: reinforcement learning on engineering control problems, with TorchRL.

Can RL beat my PID, my rule, and how close to optimal does it get? Every result here is measured
against classical baselines and against the exact optimum (dynamic programming), on the same
evaluation starts.
"""

__version__ = "0.1.0"
