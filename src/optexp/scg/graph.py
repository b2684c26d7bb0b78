"""Explicit stochastic computation graphs (thesis Definition 3) and their analysis (sec. 5.3).

A :class:`Graph` holds four kinds of nodes:

* input nodes (set externally; tensors with ``requires_grad=True`` are the parameters Θ),
* deterministic nodes (functions of their parents),
* stochastic nodes (a function of the parents that returns a ``torch.distributions.Distribution``,
  or, with ``likelihood=False``, a function that returns a sample whose likelihood is unknown, such
  as the dynamics of an MDP),
* cost nodes (scalar deterministic nodes; we minimize the expected sum of costs).

Parents may be given as :class:`NodeRef` handles or as names; names may refer to nodes added later,
so unknown parents and cycles are reported when the graph is first analysed or sampled.

Analysis follows sec. 5.3.1: influence ``v ≺ w`` (:meth:`Graph.influences`), deterministic
influence ``v ≺ᴰ w`` (:meth:`Graph.det_influences`), ``DEPS_v`` (:meth:`Graph.deps`), the costs that
make up ``Q̂_v`` (:meth:`Graph.q_hat_costs`) and Condition 1 (:meth:`Graph.check_condition1`).
A pathwise stochastic node (``reparam=True``) is analysed after the graph transformation of
sec. 5.10.1: it is a deterministic function of its parents and of an exogenous noise node.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import torch

from .baselines import Baseline, make_baseline
from .errors import (
    BaselineError,
    Condition1Error,
    CycleError,
    DuplicateNodeError,
    NodeSpecError,
    UnknownParentError,
)
from .nodes import Node, NodeKind, NodeRef

if TYPE_CHECKING:
    from .record import Sample  # Graph.sample's return type (the convenience method)

__all__ = ["Graph", "Node", "NodeKind", "NodeRef", "check_baseline_inputs"]


ParentLike = NodeRef | str


def _check_arity(node: Node) -> None:
    """A node function must accept its parents' values as positional arguments."""
    try:
        sig = inspect.signature(node.fn)  # type: ignore[arg-type]
    except (TypeError, ValueError):  # builtins without a signature: checked when called
        return
    try:
        sig.bind(*node.parents)
    except TypeError:
        raise NodeSpecError(
            f"node {node.name!r}: function{sig} cannot take its {len(node.parents)} parent"
            f" value(s) {list(node.parents)}; give it one positional argument per parent"
        ) from None


class Graph:
    """A stochastic computation graph (Definition 3), built node by node.

    Example::

        g = scg.Graph()
        theta = g.input("theta", torch.tensor(0.3, requires_grad=True))
        x = g.stochastic("x", lambda theta: torch.distributions.Normal(theta, 1.0), theta)
        g.cost("f", lambda x: x**2, x)
        s = g.sample(n=1000, seed=0)
        s.surrogate().backward()
    """

    def __init__(self) -> None:
        self._nodes: dict[str, Node] = {}
        self._cache: dict[str, Any] = {}

    # ------------------------------------------------------------------ building
    def _add(self, node: Node) -> NodeRef:
        if not isinstance(node.name, str) or not node.name:
            raise NodeSpecError(f"node name {node.name!r} is not allowed; use a non-empty string")
        if node.name in self._nodes:
            raise DuplicateNodeError(
                f"node name {node.name!r} is already used by a {self._nodes[node.name].kind.value}"
                " node; names must be unique"
            )
        if node.fn is not None and not callable(node.fn):
            raise NodeSpecError(
                f"node {node.name!r}: function {node.fn!r} is not callable; pass a function of the"
                " parents"
            )
        if node.fn is not None and "log_prob_of" not in node.extra:
            _check_arity(node)
        self._nodes[node.name] = node
        self._cache.clear()
        return NodeRef(node.name, id(self), self)

    def _parent_names(self, child: str, parents: tuple[ParentLike, ...]) -> tuple[str, ...]:
        names = []
        for p in parents:
            if isinstance(p, NodeRef):
                if p.graph_id != id(self):
                    raise UnknownParentError(
                        f"node {child!r}: parent {p.name!r} belongs to another Graph; use nodes of"
                        " this graph"
                    )
                names.append(p.name)
            elif isinstance(p, str):
                names.append(p)
            else:
                raise UnknownParentError(
                    f"node {child!r}: parent {p!r} is not a NodeRef or a node name"
                )
        return tuple(names)

    def input(self, name: str, value: Any, *, batched: bool = False) -> NodeRef:
        """Add an input node. Tensors with ``requires_grad=True`` are parameters Θ.

        Args:
            name: node name.
            value: any value passed to the children (usually a tensor of shape ``[...]``).
            batched: the leading dimension of ``value`` is the sample dimension ``n`` (e.g. a
                minibatch of data points, one joint sample per data point).
        """
        if batched and not isinstance(value, torch.Tensor):
            raise NodeSpecError(
                f"input {name!r}: batched=True needs a tensor with a leading sample dimension,"
                f" got {type(value).__name__}"
            )
        return self._add(Node(name, NodeKind.INPUT, value=value, batched=batched))

    def deterministic(
        self,
        name: str,
        fn: Callable[..., Any],
        *parents: ParentLike,
        differentiable: bool = True,
    ) -> NodeRef:
        """Add a deterministic node ``name = fn(*parents)``.

        ``differentiable=False`` declares a step without a Jacobian (e.g. ``round``); Condition 1
        then requires that every path from an input to it is blocked by a stochastic node.
        """
        return self._add(
            Node(
                name,
                NodeKind.DETERMINISTIC,
                self._parent_names(name, parents),
                fn,
                differentiable=differentiable,
            )
        )

    def stochastic(
        self,
        name: str,
        fn: Callable[..., Any],
        *parents: ParentLike,
        reparam: bool = False,
        likelihood: bool = True,
        baseline: Baseline | str | None = None,
    ) -> NodeRef:
        """Add a stochastic node distributed as ``fn(*parents)``.

        Args:
            fn: returns a ``torch.distributions.Distribution`` (or, with ``likelihood=False``, a
                sampled tensor of shape ``[n, ...]``).
            reparam: sample with ``rsample`` and use the pathwise derivative (sec. 5.10.1).
            likelihood: ``False`` for a node whose likelihood is unknown (simulator dynamics);
                allowed only where every path from an input is blocked (Condition 1).
            baseline: Theorem-2 baseline: ``None``, ``"running"``, ``"loo"`` or a
                :class:`~optexp.scg.baselines.Baseline` (e.g. ``LearnedBaseline``).
        """
        if reparam and not likelihood:
            raise NodeSpecError(
                f"node {name!r}: reparam=True needs a distribution with rsample; likelihood=False"
                " nodes return samples only"
            )
        node = Node(
            name,
            NodeKind.STOCHASTIC,
            self._parent_names(name, parents),
            fn,
            reparam=reparam,
            likelihood=likelihood,
        )
        node.baseline = make_baseline(baseline, name)
        if node.baseline is not None and reparam:
            raise NodeSpecError(
                f"node {name!r}: a baseline is only used by score-function nodes; remove it or set"
                " reparam=False"
            )
        return self._add(node)

    def log_prob(self, name: str, of: ParentLike) -> NodeRef:
        """Add a deterministic node ``name = log p(of | PARENTS_of)``, shape ``[n]``.

        Its value is the log-probability the sampler already computed (no second evaluation),
        differentiable in ``DEPS_of`` — the ``log q`` term of a variational bound, for example.
        """
        (of_name,) = self._parent_names(name, (of,))
        target = self.node(of_name)
        if target.kind is not NodeKind.STOCHASTIC or not target.likelihood:
            raise NodeSpecError(
                f"log_prob node {name!r}: {of_name!r} is not a stochastic node with a likelihood"
            )
        target_fn = target.fn
        assert target_fn is not None

        def fn(value: Any, *parent_values: Any) -> Any:
            lp = target_fn(*parent_values).log_prob(value)
            return lp.reshape(lp.shape[0], -1).sum(1)

        node = Node(name, NodeKind.DETERMINISTIC, (of_name, *target.parents), fn)
        node.extra["log_prob_of"] = of_name
        return self._add(node)

    def cost(self, name: str, fn: Callable[..., Any], *parents: ParentLike) -> NodeRef:
        """Add a cost node ``name = fn(*parents)``: one scalar per sample (``[n]`` or ``[]``)."""
        return self._add(Node(name, NodeKind.COST, self._parent_names(name, parents), fn))

    def set_value(self, name: str | NodeRef, value: Any) -> None:
        """Replace the value of an input node (e.g. the next minibatch of a ``batched`` input)."""
        node = self.node(name)
        if node.kind is not NodeKind.INPUT:
            raise NodeSpecError(
                f"set_value: node {node.name!r} is a {node.kind.value} node; only inputs have"
                " values"
            )
        if node.batched and not isinstance(value, torch.Tensor):
            raise NodeSpecError(
                f"set_value: batched input {node.name!r} needs a tensor, got {type(value).__name__}"
            )
        node.value = value

    # ------------------------------------------------------------------ access
    @property
    def nodes(self) -> dict[str, Node]:
        """Nodes by name, in insertion order."""
        return dict(self._nodes)

    def node(self, name: str | NodeRef) -> Node:
        """The node called ``name``."""
        key = name.name if isinstance(name, NodeRef) else name
        if key not in self._nodes:
            raise UnknownParentError(f"no node named {key!r}; known nodes: {sorted(self._nodes)}")
        return self._nodes[key]

    def names(self, kind: NodeKind) -> list[str]:
        """Names of all nodes of one kind, in insertion order."""
        return [n for n, node in self._nodes.items() if node.kind is kind]

    # ------------------------------------------------------------------ validation
    def validate(self) -> list[str]:
        """Check parents and acyclicity; return the nodes in topological order.

        Raises:
            UnknownParentError: a parent name is not a node of this graph.
            CycleError: the graph has a directed cycle.
            NodeSpecError: a cost node is used as a parent, or the graph has no cost node.
        """
        if "topo" in self._cache:
            return list(self._cache["topo"])
        for node in self._nodes.values():
            for p in node.parents:
                if p not in self._nodes:
                    raise UnknownParentError(
                        f"node {node.name!r}: unknown parent {p!r}; known nodes:"
                        f" {sorted(self._nodes)}"
                    )
                if self._nodes[p].kind is NodeKind.COST:
                    raise NodeSpecError(
                        f"node {node.name!r}: parent {p!r} is a cost node; costs are sinks, add a"
                        " deterministic node for the shared value instead"
                    )
        if not self.names(NodeKind.COST):
            raise NodeSpecError("the graph has no cost node; add one with Graph.cost(...)")
        order = self._toposort()
        self._cache["topo"] = order
        return list(order)

    def _toposort(self) -> list[str]:
        # Depth-first search; a grey node met again closes a cycle, which we report in full.
        state: dict[str, int] = {}
        order: list[str] = []
        for root in self._nodes:
            if state.get(root):
                continue
            stack: list[tuple[str, int]] = [(root, 0)]
            path: list[str] = []
            while stack:
                name, i = stack.pop()
                if i == 0:
                    if state.get(name) == 2:
                        continue
                    state[name] = 1
                    path.append(name)
                parents = self._nodes[name].parents
                if i < len(parents):
                    stack.append((name, i + 1))
                    p = parents[i]
                    if state.get(p) == 1:
                        cycle = [*path[path.index(p) :], p]
                        raise CycleError(
                            "the graph has a cycle "
                            + " <- ".join(repr(c) for c in cycle)
                            + "; Definition 3 requires a directed acyclic graph"
                        )
                    if not state.get(p):
                        stack.append((p, 0))
                else:
                    state[name] = 2
                    path.pop()
                    order.append(name)
        return order

    def topological_order(self) -> list[str]:
        """Node names, every parent before its children."""
        return self.validate()

    def children(self) -> dict[str, list[str]]:
        """Map from each node to its children."""
        if "children" not in self._cache:
            self.validate()
            ch: dict[str, list[str]] = {n: [] for n in self._nodes}
            for node in self._nodes.values():
                for p in node.parents:
                    ch[p].append(node.name)
            self._cache["children"] = ch
        return self._cache["children"]

    # ------------------------------------------------------------------ sec. 5.3 relations
    def influenced(self, v: str | NodeRef) -> set[str]:
        """``{w | v ≺ w}``: nodes reachable from ``v`` by a directed path (sec. 5.3.1)."""
        v = self.node(v).name
        key = f"infl:{v}"
        if key not in self._cache:
            ch = self.children()
            seen: set[str] = set()
            stack = list(ch[v])
            while stack:
                w = stack.pop()
                if w not in seen:
                    seen.add(w)
                    stack.extend(ch[w])
            self._cache[key] = seen
        return set(self._cache[key])

    def det_influenced(self, v: str | NodeRef) -> set[str]:
        """``{w | v ≺ᴰ w}``: reachable by a path whose intermediate nodes are deterministic.

        Pathwise (``reparam=True``) stochastic nodes count as deterministic (sec. 5.10.1).
        """
        v = self.node(v).name
        key = f"dinfl:{v}"
        if key not in self._cache:
            ch = self.children()
            seen: set[str] = set()
            stack = list(ch[v])
            while stack:
                w = stack.pop()
                if w in seen:
                    continue
                seen.add(w)
                if self._nodes[w].acts_deterministic:
                    stack.extend(ch[w])
            self._cache[key] = seen
        return set(self._cache[key])

    def influences(self, v: str | NodeRef, w: str | NodeRef) -> bool:
        """``v ≺ w``."""
        return self.node(w).name in self.influenced(v)

    def det_influences(self, v: str | NodeRef, w: str | NodeRef) -> bool:
        """``v ≺ᴰ w``."""
        return self.node(w).name in self.det_influenced(v)

    def noninfluenced(self, v: str | NodeRef) -> set[str]:
        """``NONINFLUENCED(v) = {w | not v ≺ w}`` minus ``v`` itself (Theorem 2)."""
        name = self.node(v).name
        return set(self._nodes) - self.influenced(name) - {name}

    def deps(self, v: str | NodeRef) -> set[str]:
        """``DEPS_v = {w ∈ Θ ∪ S | w ≺ᴰ v}`` (sec. 5.3.1); pathwise nodes are not in S here."""
        name = self.node(v).name
        out = set()
        for w, node in self._nodes.items():
            if (node.kind is NodeKind.INPUT or node.is_score) and name in self.det_influenced(w):
                out.add(w)
        return out

    def q_hat_costs(self, v: str | NodeRef) -> list[str]:
        """Names of the costs summed in ``Q̂_v = Σ_{c ≻ v} ĉ`` (sec. 5.3.1), in insertion order."""
        name = self.node(v).name
        key = f"qhat:{name}"
        if key not in self._cache:
            infl = self.influenced(name)
            self._cache[key] = [c for c in self.names(NodeKind.COST) if c in infl]
        return list(self._cache[key])

    def parameters(self) -> list[str]:
        """Input nodes whose tensor has ``requires_grad=True`` (the Θ we differentiate)."""
        return [
            n
            for n in self.names(NodeKind.INPUT)
            if isinstance(self._nodes[n].value, torch.Tensor) and self._nodes[n].value.requires_grad
        ]

    def check_condition1(self, inputs: list[str] | None = None) -> None:
        """Check Condition 1 for each input θ (default: every input that requires grad).

        For all edges ``(v, w)`` with ``θ ≺ᴰ v`` (or ``v = θ``) and ``θ ≺ᴰ w``: a deterministic
        ``w`` must be differentiable and a stochastic ``w`` must have a known likelihood.

        Raises:
            Condition1Error: naming θ, the offending node and the unblocked path's kind.
        """
        self.validate()
        thetas = self.parameters() if inputs is None else inputs
        key = f"cond1:{thetas}"
        if self._cache.get(key):
            return
        for theta in thetas:
            for w in sorted(self.det_influenced(theta)):
                node = self._nodes[w]
                if node.kind is NodeKind.DETERMINISTIC and not node.differentiable:
                    raise Condition1Error(
                        f"Condition 1 fails: non-differentiable node {w!r} is deterministically"
                        f" influenced by input {theta!r}; block the path with a stochastic node or"
                        " make the step differentiable"
                    )
                if node.kind is NodeKind.STOCHASTIC and not node.likelihood:
                    raise Condition1Error(
                        f"Condition 1 fails: stochastic node {w!r} has no likelihood but is"
                        f" deterministically influenced by input {theta!r}; give it a Distribution"
                        " or block the path with a stochastic node"
                    )
        self._cache[key] = True

    # ------------------------------------------------------------------ sampling
    def sample(self, n: int | None = None, seed: int | None = None) -> Sample:
        """Draw ``n`` independent joint samples along a leading dimension.

        Args:
            n: number of samples; may be omitted when a ``batched=True`` input fixes it.
            seed: seed for torch's global generator, restored afterwards (``None``: use it as is).

        Returns:
            A :class:`~optexp.scg.record.Sample` with ``.costs`` of shape ``[n]`` and
            ``.surrogate()``.
        """
        from .execute import run_graph  # deferred: execute builds on graph

        self.check_condition1()
        return run_graph(self, n=n, seed=seed)


def check_baseline_inputs(graph: Graph, node: str, baseline: Baseline) -> None:
    """Refuse baseline inputs influenced by ``node`` (Theorem 2 needs ``b(NONINFLUENCED(v))``)."""
    allowed = graph.noninfluenced(node)
    for name in baseline.inputs:
        graph.node(name)
        if name == node or name not in allowed:
            raise BaselineError(
                f"baseline of {node!r} reads {name!r}, which {node!r} influences (or is);"
                f" Theorem 2 allows only NONINFLUENCED({node}) = {sorted(allowed)}"
            )
