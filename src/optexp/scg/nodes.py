"""Node types of a stochastic computation graph (Definition 3): kinds, nodes and handles."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, Protocol

from torch import Tensor

from .baselines import Baseline

__all__ = ["Node", "NodeKind", "NodeRef", "NodeSource"]


class NodeSource(Protocol):
    """What a :class:`NodeRef` needs of its graph: look a node up by name."""

    def node(self, name: str) -> Node: ...


class NodeKind(StrEnum):
    """The node types of Definition 3 (plus cost nodes, which are deterministic)."""

    INPUT = "input"
    DETERMINISTIC = "deterministic"
    STOCHASTIC = "stochastic"
    COST = "cost"


@dataclass(frozen=True)
class NodeRef:
    """Handle to a node, returned by the ``Graph`` builder methods and accepted as a parent.

    For an input node, ``ref.value`` is its value and ``ref.grad`` that tensor's ``.grad``.
    """

    name: str
    graph_id: int
    graph: NodeSource | None = field(default=None, compare=False, repr=False)

    def __repr__(self) -> str:
        return f"NodeRef({self.name!r})"

    @property
    def value(self) -> Any:
        """The value of an input node (``None`` for other nodes)."""
        return None if self.graph is None else self.graph.node(self.name).value

    @property
    def grad(self) -> Tensor | None:
        """``.grad`` of an input node's tensor (the gradient estimate after ``backward()``)."""
        v = self.value
        return v.grad if isinstance(v, Tensor) else None


@dataclass
class Node:
    """One node of a stochastic computation graph.

    Attributes:
        name: unique name.
        kind: input / deterministic / stochastic / cost.
        parents: names of the parents, in the order they are passed to ``fn``.
        fn: node function (``None`` for inputs).
        value: tensor of an input node.
        batched: for inputs, whether the leading dimension of ``value`` is the sample dimension.
        reparam: stochastic node sampled with ``rsample`` (pathwise derivative, sec. 5.10.1).
        likelihood: stochastic node whose ``fn`` returns a Distribution (``False``: a sampler).
        differentiable: deterministic node whose Jacobian exists (Condition 1).
        baseline: Theorem-2 baseline of a stochastic node.
    """

    name: str
    kind: NodeKind
    parents: tuple[str, ...] = ()
    fn: Callable[..., Any] | None = None
    value: Any = None
    batched: bool = False
    reparam: bool = False
    likelihood: bool = True
    differentiable: bool = True
    baseline: Baseline | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def is_score(self) -> bool:
        """A stochastic node that takes a score-function term in the surrogate."""
        return self.kind is NodeKind.STOCHASTIC and not self.reparam

    @property
    def acts_deterministic(self) -> bool:
        """Deterministic for the ≺ᴰ relation: deterministic, cost or pathwise stochastic nodes."""
        return self.kind in (NodeKind.DETERMINISTIC, NodeKind.COST) or (
            self.kind is NodeKind.STOCHASTIC and self.reparam
        )
