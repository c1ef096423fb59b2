"""Trajectory datasets: generation with MJX, sharded storage, deterministic window loading."""
