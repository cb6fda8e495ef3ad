"""Synthesis: steered policy rollouts of composed tasks, kept when LIBERO's predicate holds, recorded at parity."""
from actvla.synthesis.run import record_synthetic, synthesize
from actvla.synthesis.worker import run_shard

__all__ = ["record_synthetic", "run_shard", "synthesize"]
