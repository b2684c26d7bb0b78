"""Samplers: ``collect(policy, n_steps) -> Batch`` (sec. 3.5)."""

from optexp.sampling.batch import Batch
from optexp.sampling.single_path import SinglePathSampler

__all__ = ["Batch", "SinglePathSampler"]
