"""Error types of :mod:`optexp.scg`.

Every error is an :class:`optexp.errors.SCGError` (an ``OptexpError``, a :class:`ValueError`)
with a one-line message that names the offending node or value and says what is allowed. This
module and :mod:`optexp.errors` are the only parts of optexp that ``optexp.scg`` imports.
"""

from __future__ import annotations

from optexp.errors import SCGError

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
    "SCGWarning",
    "TraceError",
    "UnknownParentError",
]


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


class SCGWarning(UserWarning):
    """A gradient that is correct but costlier than it looks (e.g. a cost that mixes samples)."""
