"""Algorithm 4: the gradient estimator as its own reverse pass through the graph.

This does not build the surrogate loss. It walks the graph in reverse topological order and keeps
``g_v`` at every non-stochastic node, using only *local* derivatives of each node (a
vector-Jacobian product ``(∂v/∂w)ᵀ g_v`` of one node function, or ``∂/∂w log p(v | PARENTS_v)``
times ``Q̂_v`` at a stochastic node), so it cross-checks :func:`optexp.scg.surrogate.surrogate`.

The thesis listing writes ``Q̂_w`` in the stochastic branch; the derivation (Eq. 38) multiplies the
score of ``v`` by the costs downstream of ``v``, ``Q̂_v``, which is what we use. Pathwise nodes are
handled after the transformation of sec. 5.10.1: a deterministic function of the parents with the
recorded noise. Parameters captured inside node functions (e.g. ``nn.Module`` weights) are found in
each local derivative and treated as extra input nodes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from .errors import NodeSpecError
from .nodes import NodeKind
from .record import Sample

__all__ = ["Algorithm4Result", "algorithm4"]


@dataclass
class Algorithm4Result:
    """Gradient estimates: ``inputs[name]`` for input nodes, ``params`` for captured leaves."""

    inputs: dict[str, Tensor] = field(default_factory=dict)
    params: list[tuple[Tensor, Tensor]] = field(default_factory=list)

    def param_grad(self, p: Tensor) -> Tensor | None:
        """The gradient found for the captured parameter ``p`` (``None`` if none)."""
        for q, g in self.params:
            if q is p:
                return g
        return None


def _captured_leaves(outputs: Tensor, exclude: set[int]) -> list[Tensor]:
    """Leaf tensors requiring grad reached from ``outputs``' autograd graph, except ``exclude``."""
    found: list[Tensor] = []
    seen_fn: set[int] = set()
    seen_var: set[int] = set()
    stack = [outputs.grad_fn]
    while stack:
        fn = stack.pop()
        if fn is None or id(fn) in seen_fn:
            continue
        seen_fn.add(id(fn))
        var = getattr(fn, "variable", None)
        if var is not None and id(var) not in exclude and id(var) not in seen_var:
            seen_var.add(id(var))
            found.append(var)
        stack.extend(f for f, _ in fn.next_functions)
    return found


def _leaf(x: Any) -> Any:
    if isinstance(x, Tensor) and torch.is_floating_point(x):
        return x.detach().requires_grad_(True)
    return x


def algorithm4(sample: Sample, *, baselines: bool = False) -> Algorithm4Result:
    """Run Algorithm 4 on a sample of an explicit graph.

    Args:
        sample: from ``Graph.sample`` (not a trace).
        baselines: subtract the baseline values recorded by the last ``surrogate()`` call on this
            sample (``sample.baseline_values``), as Theorem 2 allows.

    Returns:
        Estimates of ``∂/∂θ E[Σ c]`` for every input node that requires grad and for every
        captured parameter, averaged over the samples like the ``"mean"`` surrogate.
    """
    graph = sample.graph
    if graph is None:
        raise NodeSpecError("algorithm4 needs a Sample of an explicit Graph; got a traced one")
    order = graph.validate()
    nodes = graph.nodes
    weights = sample.sample_weights()  # mean over samples (1/n) or enumeration weights
    g: dict[str, Tensor | None] = {}
    for name in order:  # initialization at output nodes
        g[name] = weights.clone() if nodes[name].kind is NodeKind.COST else None
    param_g: dict[int, list[Any]] = {}
    vals = sample.values
    for v in reversed([k for k in order if nodes[k].kind is not NodeKind.INPUT]):  # reverse pass
        node = nodes[v]
        # "if not ISSTOCHASTIC(w)": inputs, deterministic and pathwise parents receive g.
        targets = [
            i
            for i, w in enumerate(node.parents)
            if nodes[w].kind is not NodeKind.STOCHASTIC or nodes[w].reparam
        ]
        if node.is_score:
            if not node.likelihood:
                continue
            seed = sample.q_hat(v)
            if baselines and v in sample.baseline_values:
                seed = seed - sample.baseline_values[v]
            seed = seed * weights  # Q̂_v, per sample
        else:
            gv = g[v]
            if gv is None:
                continue
            seed = gv
        leaves = [_leaf(vals[w]) if i in targets else vals[w] for i, w in enumerate(node.parents)]
        if node.kind is NodeKind.STOCHASTIC:
            dist = node.fn(*leaves)  # type: ignore[misc]
            if node.reparam:
                with torch.random.fork_rng(devices=[]):
                    torch.set_rng_state(sample.rng_states[v])
                    is_b = any(sample.batched[p] for p in node.parents)
                    shape = torch.Size() if is_b else torch.Size([sample.n])
                    out = dist.rsample(shape)
            else:
                lp = dist.log_prob(vals[v])
                out = lp.reshape(sample.n, -1).sum(1)  # log p(v | PARENTS_v), shape [n]
        else:
            out = node.fn(*leaves)  # type: ignore[misc]
            if node.kind is NodeKind.COST and out.dim() == 0:
                out = out.expand(sample.n)
        if not isinstance(out, Tensor) or not out.requires_grad:
            continue
        wrt_idx = [i for i in targets if isinstance(leaves[i], Tensor) and leaves[i].requires_grad]
        exclude = {id(leaves[i]) for i in wrt_idx}
        captured = _captured_leaves(out, exclude)
        wrt = [leaves[i] for i in wrt_idx] + captured
        if not wrt:
            continue
        grads = torch.autograd.grad(out, wrt, grad_outputs=seed.to(out.dtype), allow_unused=True)
        for i, gr in zip(wrt_idx, grads[: len(wrt_idx)], strict=True):
            if gr is None:
                continue
            w = node.parents[i]
            # g_w += (∂v/∂w)ᵀ g_v   or   g_w += (∂/∂w log p(v | PARENTS_v)) Q̂_v   (Algorithm 4)
            old = g[w]
            g[w] = gr if old is None else old + gr
        for p, gr in zip(captured, grads[len(wrt_idx) :], strict=True):
            if gr is None:
                continue
            if id(p) in param_g:
                param_g[id(p)][1] = param_g[id(p)][1] + gr
            else:
                param_g[id(p)] = [p, gr]
    result = Algorithm4Result()
    for name in graph.names(NodeKind.INPUT):
        val = nodes[name].value
        if isinstance(val, Tensor) and val.requires_grad:
            gv = g[name]
            result.inputs[name] = torch.zeros_like(val) if gv is None else gv.detach()
    result.params = [(p, gr.detach()) for p, gr in param_g.values()]
    return result
