"""Benchmarks: where the speed and quality targets live (never in timed tests).

``python -m rl4eng.bench quality``  every env x algo x 5 seeds, the table of the README
``python -m rl4eng.bench speed``    plant-steps/s, training frames/s, time to target, memory
``python -m rl4eng.bench sb3``      Stable-Baselines3's PPO and DQN in our paired comparison
"""
