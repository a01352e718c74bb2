"""Synthetic annotated datasets: spec, deterministic sampling, per-shard work, writers, executors."""
