"""Quadrotor racing through gates: dynamics, tracks, task kernels and the env."""
