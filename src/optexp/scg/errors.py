"""Error types of :mod:`optexp.scg`.

Every error is a :class:`ValueError` subclass with a one-line message that names the offending
value and says what is allowed.
"""

from __future__ import annotations

__all__ = [
    "BaselineError",
    "Condition1Error",
    "CycleError",
    "DuplicateNodeError",
    "InvalidValueError",
    "MMBoundError",
    "NodeSpecError",
    "NonScalarCostError",
    "ReparamError",
    "SCGError",
    "TraceError",
    "UnknownParentError",
]


class SCGError(ValueError):
    """Base class of every error raised by :mod:`optexp.scg`."""


class DuplicateNodeError(SCGError):
    """Two nodes of one graph share a name."""


class UnknownParentError(SCGError):
    """A node names a parent that the graph does not contain."""


class CycleError(SCGError):
    """The parent relation has a cycle; Definition 3 requires a DAG."""


class NonScalarCostError(SCGError):
    """A cost node produced something other than one scalar per sample."""


class Condition1Error(SCGError):
    """A non-differentiable step lies on an unblocked path from an input (Condition 1)."""


class ReparamError(SCGError):
    """``reparam=True`` on a distribution without ``rsample``."""


class BaselineError(SCGError):
    """A baseline that would bias the estimator (Theorem 2) or is misconfigured."""


class MMBoundError(SCGError):
    """The two conditions of the MM bound (sec. 5.9, Eq. 41) do not hold."""


class NodeSpecError(SCGError):
    """A node function returned a value of the wrong kind or shape."""


class TraceError(SCGError):
    """Misuse of the tracing front end (``scg.trace`` / ``scg.sample`` / ``scg.cost``)."""


class InvalidValueError(SCGError):
    """A NaN or infinite cost, or a distribution whose arguments are invalid (NaN, out of range)."""
