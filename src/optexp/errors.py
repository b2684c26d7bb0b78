"""The one error hierarchy of optexp (a leaf module: it imports nothing of optexp).

Every error a user can cause is an :class:`OptexpError` with a one-line message that names the bad
value and what is allowed; the CLI prints it as one line and exits with status 2. They subclass
:class:`ValueError` as well, so code that caught the bad value as a ``ValueError`` keeps working.

* :class:`ConfigError` — a bad configuration value or key (flag, file, keyword, preset).
* :class:`EnvError` — a bad environment id, option or behaviour (space, step, reset).
* :class:`CheckpointError` — no usable checkpoint, or a damaged run folder.
* :class:`NonFiniteError` — a NaN or infinity from the environment or an update.
* :class:`SCGError` — a stochastic computation graph that cannot give an unbiased gradient.
"""

from __future__ import annotations

__all__ = [
    "CheckpointError",
    "ConfigError",
    "EnvError",
    "NonFiniteError",
    "OptexpError",
    "SCGError",
]


class OptexpError(ValueError):
    """Base class of every error optexp raises for bad input or bad data."""


class ConfigError(OptexpError):
    """A bad configuration value or key (the CLI prints it as one line, exit status 2)."""


class EnvError(OptexpError):
    """A bad environment id, option or behaviour (reported as one line by the CLI)."""


class CheckpointError(OptexpError):
    """No usable checkpoint (reported as one line by the CLI)."""


class NonFiniteError(OptexpError):
    """A NaN or infinite value from the environment or an update (one line on the CLI)."""


class SCGError(OptexpError):
    """Base class of every error raised by :mod:`optexp.scg`."""
