# @package _global_
# PPO on the shelf: one batch is one episode of each plant.
algo:
  steps_per_batch: 16
