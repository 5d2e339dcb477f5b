"""Experiments: the registry, settings, runs, executors, checkpoints, summaries and sweeps."""
