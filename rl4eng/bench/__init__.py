"""Benchmarks: where the speed and quality targets live (never in timed tests).

``python -m rl4eng.bench quality``     every env x algo x 5 seeds: docs/results/quality.md
``python -m rl4eng.bench conditions``  the varying tank on a condition grid: docs/results/conditions.md
``python -m rl4eng.bench speed``       plant-steps/s, frames/s, time to target: docs/results/speed.md
``python -m rl4eng.bench sb3``         Stable-Baselines3's PPO and DQN in our paired comparison
"""
