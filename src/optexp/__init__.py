"""optexp: John Schulman's *Optimizing Expectations* (2016) as a PyTorch library.

TRPO with GAE and trust-region value fitting (thesis ch. 3-4), and stochastic computation graphs
(ch. 5, :mod:`optexp.scg`).
"""

from optexp.agent import Agent, load
from optexp.config import ConfigError, TrainConfig, make_config
from optexp.run.trainer import RunResult, train

__version__ = "0.1.0"

__all__ = [
    "Agent",
    "ConfigError",
    "RunResult",
    "TrainConfig",
    "__version__",
    "load",
    "make_config",
    "train",
]
