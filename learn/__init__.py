"""Torch PPO (rsl_rl's algorithm), rollout storage, the runner and its buffer hooks, packs of runs."""
