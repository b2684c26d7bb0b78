"""optexp: John Schulman's *Optimizing Expectations* (2016) as a PyTorch library.

TRPO with GAE and trust-region value fitting (thesis ch. 3-4), and stochastic computation graphs
(ch. 5, :mod:`optexp.scg`).

The top-level names are imported lazily (module ``__getattr__``), so that ``import optexp.scg``
loads neither the trainer nor gymnasium.
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from optexp.agent import Agent, load
    from optexp.config import TrainConfig, make_config
    from optexp.errors import ConfigError
    from optexp.run.trainer import RunResult, train

__version__ = "0.1.0"

# name -> module that defines it
_LAZY = {
    "Agent": "optexp.agent",
    "load": "optexp.agent",
    "ConfigError": "optexp.errors",
    "TrainConfig": "optexp.config",
    "make_config": "optexp.config",
    "RunResult": "optexp.run.trainer",
    "train": "optexp.run.trainer",
}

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


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        if not name.startswith("_") and importlib.util.find_spec(f"optexp.{name}") is not None:
            return importlib.import_module(f"optexp.{name}")  # a submodule, e.g. optexp.run
        raise AttributeError(f"module 'optexp' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})
