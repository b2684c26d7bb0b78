"""Policy optimization algorithms: each exposes ``update(obs, actions, advantages) -> stats``."""

from optexp.algos.trpo import TRPO, surrogate_loss

ALGORITHMS = ("trpo",)

__all__ = ["ALGORITHMS", "TRPO", "surrogate_loss"]
