"""Forward pass of an explicit graph: ``n`` joint samples, or an exact enumeration.

The sample dimension is the leading one. A node is *batched* when one of its parents is (or, for
inputs, when declared ``batched=True``); an unbatched stochastic node draws ``n`` samples with
``sample((n,))``. Runtime checks back up the static Condition 1 check of the graph: a parameter
reaching a step without a gradient path is reported, not silently dropped.
"""

from __future__ import annotations

import itertools
from typing import Any

import torch
from torch import Tensor
from torch.distributions import Distribution

from .errors import (
    Condition1Error,
    InvalidValueError,
    NodeSpecError,
    NonScalarCostError,
    ReparamError,
    SCGError,
)
from .gradcheck import DropRecorder, check_drops, check_output, check_parents, check_support
from .graph import Graph, check_baseline_inputs
from .nodes import Node, NodeKind
from .record import Sample, StochasticRecord, own_log_prob

__all__ = ["run_graph"]


def _needs_grad(x: Any) -> bool:
    return isinstance(x, Tensor) and x.requires_grad


def _reduce_log_prob(lp: Tensor, n: int, name: str) -> Tensor:
    """Sum a log-prob of shape ``[n, ...]`` over the node's own dimensions → ``[n]``."""
    if lp.dim() == 0 or lp.shape[0] != n:
        raise NodeSpecError(
            f"node {name!r}: log_prob has shape {list(lp.shape)}; expected a leading sample"
            f" dimension of size {n}"
        )
    return lp if lp.dim() == 1 else lp.reshape(n, -1).sum(1)


def _frozen(x: Any) -> Any:
    return x.detach().clone() if isinstance(x, Tensor) else x


def _tile(x: Any, m: int) -> Any:
    return x.repeat_interleave(m, dim=0) if isinstance(x, Tensor) else x


def _support_grid(dist: Distribution, name: str, batch_shape: torch.Size) -> Tensor:
    """All joint configurations of a discrete node with per-sample shape ``batch_shape``."""
    if not dist.has_enumerate_support or dist.event_shape != torch.Size():
        raise NodeSpecError(
            f"node {name!r}: exact enumeration needs a discrete distribution with scalar events"
            f" (Bernoulli, Categorical, ...), got {type(dist).__name__}"
        )
    sup = dist.enumerate_support(expand=False).reshape(-1)
    k, e = sup.numel(), int(torch.Size(batch_shape).numel())
    if k**e > 1_000_000:
        raise NodeSpecError(f"node {name!r}: {k}^{e} configurations are too many to enumerate")
    idx = torch.tensor(list(itertools.product(range(k), repeat=e)), dtype=torch.long)
    return sup[idx.reshape(-1, *batch_shape)] if e else sup


def run_graph(
    graph: Graph,
    n: int | None,
    seed: int | None,
    *,
    fixed: dict[str, Tensor] | None = None,
    rng_states: dict[str, Tensor] | None = None,
    weights: Tensor | None = None,
    enumerate_: bool = False,
) -> Sample:
    """Evaluate ``graph`` once for ``n`` joint samples (see module docstring).

    Args:
        graph: the graph.
        n: number of samples (``None``: from a batched input; ignored when enumerating).
        seed: seeds torch's generator inside a forked RNG state (``None``: use the global state).
        fixed: values for score-function nodes (replays keep the old samples).
        rng_states: RNG states to reuse for pathwise nodes (replays keep the old noise).
        weights: carried into the returned sample (enumeration weights of a replayed sample).
        enumerate_: enumerate every configuration of the discrete stochastic nodes instead.
    """
    order = graph.validate()
    nodes = graph.nodes
    key = tuple(id(nodes[k].baseline) for k in order)  # a baseline may be set after building
    if graph._cache.get("baselines_checked") != key:
        for name in order:
            node = nodes[name]
            if node.baseline is not None:
                check_baseline_inputs(graph, name, node.baseline)
        graph._cache["baselines_checked"] = key
    if enumerate_:
        n = 1
    elif n is None:
        sizes = {nodes[k].value.shape[0] for k in order if nodes[k].batched}
        if len(sizes) != 1:
            raise NodeSpecError(
                "sample(n=None) needs exactly one leading size among batched inputs, got"
                f" {sorted(sizes)}; pass n"
            )
        n = sizes.pop()
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise NodeSpecError(f"n={n!r} is not allowed; use a positive int")
    fixed = fixed or {}
    rng_states = rng_states or {}
    with torch.random.fork_rng(devices=[], enabled=seed is not None):
        if seed is not None:
            torch.manual_seed(seed)
        return _forward(graph, order, nodes, n, fixed, rng_states, weights, enumerate_)


def _forward(
    graph: Graph,
    order: list[str],
    nodes: dict[str, Node],
    n: int,
    fixed: dict[str, Tensor],
    rng_states: dict[str, Tensor],
    weights: Tensor | None,
    enumerate_: bool,
) -> Sample:
    fw = _Forward(graph, nodes, n, fixed, rng_states, enumerate_)
    for name in order:
        node = nodes[name]
        if node.kind is NodeKind.INPUT:
            fw.input(node)
        elif node.kind in (NodeKind.DETERMINISTIC, NodeKind.COST):
            fw.deterministic(node)
        elif not node.likelihood:
            fw.likelihood_free(node)
        else:
            fw.stochastic(node)
    if fw.grad_on:
        graph._cache["grad_checked"] = True
    return fw.sample(order, weights)


class _Forward:
    """State of one forward pass: node values, which are batched, log-probabilities, RNG states.

    One method per node kind. ``n`` grows during an enumeration (each discrete node multiplies
    the configurations by its support size; earlier values are tiled to match).
    """

    def __init__(
        self,
        graph: Graph,
        nodes: dict[str, Node],
        n: int,
        fixed: dict[str, Tensor],
        rng_states: dict[str, Tensor],
        enumerate_: bool,
    ) -> None:
        self.graph, self.nodes, self.n = graph, nodes, n
        self.fixed, self.rng_states, self.enumerate_ = fixed, rng_states, enumerate_
        self.vals: dict[str, Any] = {}
        self.batched: dict[str, bool] = {}
        self.log_probs: dict[str, Tensor | None] = {}
        self.states: dict[str, Tensor] = {}
        self.grad_on = torch.is_grad_enabled()
        # Checks 2 and 3 of gradcheck run on the first sample of each version of the graph.
        self.thorough = self.grad_on and not graph._cache.get("grad_checked", False)
        self.stop_fns: list[Any] = []  # grad_fns of earlier node values: reachability stops there
        self.random: dict[str, bool] = {}  # node values computed from stochastic nodes' samples
        self.protected: dict[int, str] = {}  # recorded values by id (thorough pass)
        self.versions: list[tuple[str, Tensor, int]] = []
        self.input_names: dict[int, str] = {}
        if self.thorough:
            self.input_names = {
                id(nd.value): k for k, nd in nodes.items() if nd.kind is NodeKind.INPUT
            }

    # ------------------------------------------------------------------ helpers
    def _args(self, node: Node) -> tuple[list[Any], bool]:
        return [self.vals[p] for p in node.parents], any(self.batched[p] for p in node.parents)

    def call(self, node: Node, args: list[Any]) -> tuple[Any, list[tuple[str, list[Tensor]]]]:
        """``node.fn(*args)``, recording gradient-dropping ops on a thorough pass."""
        if not self.thorough:
            return node.fn(*args), []  # type: ignore[misc]
        random = [
            a
            for p, a in zip(node.parents, args, strict=True)
            if self.random.get(p) and self.batched[p] and isinstance(a, Tensor)
        ]
        rec = DropRecorder(node=node.name, n=self.n, random=random, protected=self.protected)
        with rec:
            out = node.fn(*args)  # type: ignore[misc]
        rec.check_mixing(out)
        return out, rec.drops

    def record(self, kind: str, value: Any, node: str) -> None:
        """Remember a node's value: an in-place write into it later is refused."""
        if isinstance(value, Tensor):
            self.versions.append((f"{kind} node {node!r}", value, value._version))
            if self.thorough:
                self.protected.setdefault(id(value), node)

    def _thorough_checks(self, node: Node, args: list[Any], out: Any, drops: list[Any]) -> None:
        if not self.thorough or not isinstance(out, Tensor):
            return
        check_parents(node.name, node.parents, args, out, {id(f) for f in self.stop_fns}, drops)
        check_drops(node.name, drops, out, self.input_names)
        if out.grad_fn is not None:
            self.stop_fns.append(out.grad_fn)

    def _grad_parents(self, node: Node, args: list[Any]) -> list[str]:
        return [p for p, a in zip(node.parents, args, strict=True) if _needs_grad(a)]

    # ------------------------------------------------------------------ node kinds
    def input(self, node: Node) -> None:
        if node.batched and node.value.shape[0] != self.n:
            raise NodeSpecError(
                f"input {node.name!r}: batched value has leading size {node.value.shape[0]};"
                f" the sample has n={self.n}"
            )
        self.vals[node.name], self.batched[node.name] = node.value, node.batched

    def deterministic(self, node: Node) -> None:
        """A deterministic or cost node; Condition 1 checks where parents carry gradients."""
        name, n = node.name, self.n
        args, is_b = self._args(node)
        of = node.extra.get("log_prob_of")
        out, drops = (self.log_probs[of], []) if of is not None else self.call(node, args)
        if self.grad_on and of is None:
            if not node.differentiable:
                grad_parents = self._grad_parents(node, args)
                if grad_parents:
                    raise Condition1Error(
                        f"Condition 1 fails: non-differentiable node {name!r} receives"
                        f" gradients from {grad_parents}; block the path with a stochastic node"
                    )
            else:
                check_output(name, node.parents, args, out)  # Condition 1, check 1
                self._thorough_checks(node, args, out, drops)
        if node.kind is NodeKind.COST:
            out = _check_cost(name, out, is_b, n)
            is_b = True
        elif is_b and (not isinstance(out, Tensor) or out.dim() == 0 or out.shape[0] != n):
            shape = list(out.shape) if isinstance(out, Tensor) else type(out).__name__
            raise NodeSpecError(
                f"node {name!r} has batched parents but returned {shape}; keep the leading"
                f" sample dimension of size {n} (do not reduce over samples)"
            )
        self.vals[name], self.batched[name] = out, is_b
        self.random[name] = any(self.random.get(p, False) for p in node.parents)
        self.record(node.kind.value, out, name)

    def likelihood_free(self, node: Node) -> None:
        """A sampler without a density (simulator dynamics), allowed behind a stochastic node."""
        name, n = node.name, self.n
        args, is_b = self._args(node)
        if self.grad_on:
            grad_parents = self._grad_parents(node, args)
            if grad_parents:
                raise Condition1Error(
                    f"Condition 1 fails: node {name!r} has no likelihood but its parents"
                    f" {grad_parents} carry gradients; block the path with a stochastic node"
                )
        if self.enumerate_:
            raise NodeSpecError(f"node {name!r}: likelihood=False nodes cannot be enumerated")
        if name in self.fixed:
            out = self.fixed[name]
        elif is_b:
            out = node.fn(*args)  # type: ignore[misc]
        else:
            out = torch.stack([torch.as_tensor(node.fn(*args)) for _ in range(n)])  # type: ignore[misc]
        out = torch.as_tensor(out).detach()
        if out.dim() == 0 or out.shape[0] != n:
            raise NodeSpecError(
                f"node {name!r}: sampler returned shape {list(out.shape)}; expected [n={n}, ...]"
            )
        self.vals[name], self.batched[name], self.log_probs[name] = out, True, None
        self.random[name] = True
        self.record("stochastic", out, name)

    def _enumerate(self, node: Node, dist: Distribution, is_b: bool) -> Tensor:
        """Every configuration of ``node`` for every earlier one: tiles the earlier values."""
        if node.reparam:
            raise NodeSpecError(f"node {node.name!r}: pathwise nodes cannot be enumerated")
        bshape = dist.batch_shape[1:] if is_b else dist.batch_shape
        grid = _support_grid(dist, node.name, bshape)  # [m, *bshape]
        m, k_old = grid.shape[0], self.n
        self.n = k_old * m
        for k in self.vals:
            if self.batched[k]:
                self.vals[k] = _tile(self.vals[k], m)
        for k, lp in self.log_probs.items():
            self.log_probs[k] = _tile(lp, m)
        return grid.repeat(k_old, *([1] * (grid.dim() - 1)))

    def stochastic(self, node: Node) -> None:
        """A node with a distribution: sampled, pathwise, replayed or enumerated."""
        name = node.name
        args, is_b = self._args(node)
        dist, drops = _make_dist(node, args, self.call)
        if self.thorough and not node.reparam:
            check_support(f"node {name!r}", dist)
        shape = torch.Size() if is_b else torch.Size([self.n])
        if self.enumerate_:
            value = self._enumerate(node, dist, is_b)
            args, _ = self._args(node)
            dist, drops = _make_dist(node, args, self.call)
        elif node.reparam:
            if not dist.has_rsample:
                raise ReparamError(
                    f"node {name!r}: reparam=True but {type(dist).__name__} has no rsample; use"
                    " reparam=False (score function) or a reparameterizable distribution"
                )
            if name in self.rng_states:
                torch.set_rng_state(self.rng_states[name])
            self.states[name] = torch.get_rng_state()
            value = dist.rsample(shape)
        elif name in self.fixed:
            value = self.fixed[name]
        else:
            value = dist.sample(shape)
        own = not self.enumerate_ and name not in self.fixed  # drawn here: in the support
        lp = _reduce_log_prob(
            own_log_prob(dist, value) if own else dist.log_prob(value), self.n, name
        )
        if self.grad_on:
            # Condition 1: a score node needs d/dθ log p; a pathwise node a differentiable draw.
            out = value if node.reparam else lp
            what = "sample (pathwise)" if node.reparam else "log-probability"
            check_output(name, node.parents, args, out, what)
            self._thorough_checks(node, args, out, drops)
        self.vals[name], self.batched[name], self.log_probs[name] = value, True, lp
        self.random[name] = True
        self.record("stochastic", value, name)
        self.versions.append((f"the log-probability of node {name!r}", lp, lp._version))

    # ------------------------------------------------------------------ result
    def sample(self, order: list[str], weights: Tensor | None) -> Sample:
        graph, vals = self.graph, self.vals
        cost_values = {c: vals[c] for c in graph.names(NodeKind.COST)}
        records: dict[str, StochasticRecord] = {}
        for name in order:
            node = self.nodes[name]
            if node.kind is not NodeKind.STOCHASTIC:
                continue
            base = node.baseline
            records[name] = StochasticRecord(
                name=name,
                value=vals[name],
                log_prob=self.log_probs[name],
                reparam=node.reparam,
                influenced_costs=tuple(graph.q_hat_costs(name)),
                baseline=base,
                # Copied now: b may depend only on what is known when the node is sampled.
                baseline_inputs=tuple(_frozen(vals[i]) for i in base.inputs) if base else (),
                baseline_state=base.state() if base is not None else None,
            )
        if self.enumerate_:  # weights: the probability of each configuration
            ref = next(iter(cost_values.values()))
            total = torch.zeros(self.n, dtype=ref.dtype)
            for lp in self.log_probs.values():
                if lp is not None:
                    total = total + lp.detach()
            weights = total.exp()
        out = Sample(
            n=self.n,
            stochastic=records,
            cost_values=cost_values,
            weights=weights,
            graph=graph,
            values=vals,
            batched=self.batched,
            rng_states=self.states,
            versions=self.versions,
        )
        out.check_unchanged()  # a later node function wrote into an earlier value
        return out


def _make_dist(node: Node, args: list[Any], call: Any) -> tuple[Distribution, list[Any]]:
    """Build a stochastic node's distribution; torch's argument errors name the node."""
    try:
        dist, drops = call(node, args)
    except SCGError:
        raise
    except ValueError as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise InvalidValueError(f"node {node.name!r}: invalid distribution arguments: {msg}") from e
    if not isinstance(dist, Distribution):
        raise NodeSpecError(
            f"node {node.name!r}: function returned {type(dist).__name__}; a stochastic node must"
            " return a torch.distributions.Distribution (or use likelihood=False)"
        )
    return dist, drops


def _check_cost(name: str, out: Any, is_b: bool, n: int) -> Tensor:
    """A cost is one scalar per sample: shape ``[n]`` (batched) or ``[]`` (shared)."""
    if not isinstance(out, Tensor):
        try:
            out = torch.as_tensor(out, dtype=torch.get_default_dtype())
        except (TypeError, ValueError, RuntimeError):
            raise NonScalarCostError(
                f"cost {name!r} returned {type(out).__name__}; a cost must be a real scalar per"
                " sample"
            ) from None
    if not torch.is_floating_point(out):
        raise NonScalarCostError(
            f"cost {name!r} has dtype {out.dtype}; costs must be floating point"
        )
    expected = [n] if is_b else []
    if list(out.shape) != expected:
        raise NonScalarCostError(
            f"cost {name!r} has shape {list(out.shape)}; a cost must be one scalar per sample,"
            f" shape {expected} here (sum or average the extra dimensions inside the cost)"
        )
    return out if is_b else out.expand(n)
