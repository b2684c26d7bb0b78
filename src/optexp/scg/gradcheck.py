"""Run-time Condition-1 checks of an explicit graph: gradients that a node function drops.

Condition 1 (sec. 5.3.1) asks that every deterministic node on an unblocked path from a parameter
θ has a Jacobian, and every such stochastic node a differentiable likelihood. A node function that
silently drops θ's gradient (``(x > t).float()``, ``round``, ``argmax``, ``.detach()``) violates it
and the estimate would be wrong without a word. Three checks, from cheap to thorough:

1. every call: a node whose parents carry gradients but whose output (value, or log-probability
   for a score-function node) carries none — :func:`check_output`;
2. first sample of a graph: each parent that carries a gradient must reach the output's autograd
   graph (``d = t0·x + 1[x > t1]`` loses ``t1`` only) — :func:`check_parents`;
3. first sample of a graph: every op that takes a tensor carrying a gradient and returns one that
   does not (a comparison, ``round``, ``argmax``, ``detach``, ``.item()``) is recorded by a
   :class:`DropRecorder`; each parameter (an input node or a tensor captured by the function,
   e.g. ``nn.Module`` weights) behind such an op must still reach the output — :func:`check_drops`.

Ops whose derivative is zero by definition (``round``, ``floor``, ``ceil``, ``trunc``, ``sign``)
return a tensor that requires grad, so they are recognized by their autograd node
(:data:`ZERO_GRAD_FNS`): every check treats them as dropping the gradient.

What cannot be detected: a parameter that reaches the output both through a differentiable path
and through a step (``t·x + 1[x > t]``, or ``1[x > t[1]] + t[0]·x`` with one tensor ``t``).
Autograd sees only the differentiable path, and a discontinuous step (``1[x > t]``) cannot be told
from a continuous piecewise function (``torch.where(x > 0, x, 0)``, ReLU) by looking at the ops;
only the first has a wrong pathwise derivative.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor
from torch.distributions import Distribution
from torch.overrides import TorchFunctionMode

from .errors import Condition1Error, NodeSpecError
from .mixing import mixes_samples

__all__ = [
    "ZERO_GRAD_FNS",
    "DropRecorder",
    "check_drops",
    "check_output",
    "check_parents",
    "check_support",
    "drops_gradient",
    "grad_leaves",
    "reaches",
]

_ESCAPES = frozenset({"item", "tolist", "numpy", "__float__", "__int__", "__bool__", "__index__"})


def _zero_grad_fns() -> frozenset[type]:
    """Autograd node types whose backward is zero by definition (integer-valued float ops)."""
    x = torch.zeros(1, requires_grad=True)
    ops = (torch.round, torch.floor, torch.ceil, torch.trunc, torch.sign, torch.sgn)
    fns = {type(op(x).grad_fn) for op in ops} | {type(torch.round(x, decimals=1).grad_fn)}
    return frozenset(fns)


ZERO_GRAD_FNS: frozenset[type] = _zero_grad_fns()


def _carries_grad(t: Tensor) -> bool:
    """``t`` carries a gradient that is not structurally zero."""
    return t.requires_grad and type(t.grad_fn) not in ZERO_GRAD_FNS


def _tensors(obj: Any) -> list[Tensor]:
    if isinstance(obj, Tensor):
        return [obj]
    if isinstance(obj, (list, tuple)):
        return [t for o in obj for t in _tensors(o)]
    if isinstance(obj, dict):
        return _tensors(list(obj.values()))
    return []


def drops_gradient(outs: list[Tensor]) -> bool:
    """Whether an op whose inputs carry a gradient dropped it in its outputs ``outs``.

    One output: it carries no gradient, or a structurally zero one. Several (``max``, ``sort``,
    ``broadcast_tensors``): an integer part (indices) or a zero-derivative one; a float part
    without gradient came from an input without one (``broadcast_tensors(loc, scale)``).
    """
    dead = [o for o in outs if not _carries_grad(o)]
    if not dead:
        return False
    return len(outs) == 1 or any(not o.is_floating_point() or o.requires_grad for o in dead)


class DropRecorder(TorchFunctionMode):
    """Records ops that take a tensor carrying a gradient and return none that carries one.

    On the thorough pass it also refuses, naming the node and the op, an op that mixes the
    samples of a per-sample random value (:mod:`optexp.scg.mixing`) and an in-place write into
    an earlier node's value.

    Args:
        node: the node whose function runs under this mode (for messages).
        n: the number of samples.
        random: tensors computed from stochastic nodes' samples (leading dimension ``n``).
        protected: earlier nodes' values by ``id`` (their names), which must not be written.
    """

    def __init__(
        self,
        *,
        node: str = "",
        n: int = 0,
        random: list[Tensor] | None = None,
        protected: dict[int, str] | None = None,
    ) -> None:
        super().__init__()
        self.drops: list[tuple[str, list[Tensor]]] = []
        self.node, self.n = node, n
        self._keep = list(random or [])  # holds the tensors so that their ids stay valid
        self._random = {id(t) for t in self._keep}
        self.protected = protected or {}
        self.mixed: dict[int, str] = {}  # id of a tensor that mixes samples -> the op that did

    def check_mixing(self, value: Any) -> None:
        """Refuse a node value (a tensor, or a distribution's parameters) that mixes samples."""
        ts = _tensors(value) if not isinstance(value, Distribution) else _dist_tensors(value)
        op = next((self.mixed[id(t)] for t in ts if id(t) in self.mixed), None)
        if op is not None:
            raise NodeSpecError(
                f"node {self.node!r}: op {op!r} mixes the samples of a random value (row i of"
                " its result reads other rows), so each sample's score terms would miss costs"
                " that it changes in other rows; keep every row a function of its own sample,"
                " or use scg.trace(), which treats such a cost as a cost of the whole batch"
            )

    def _is_random(self, t: Any) -> bool:
        return id(t) in self._random

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        name = getattr(func, "__name__", repr(func))
        if self.protected and args and name[-1:] == "_" and name[-2:] != "__":
            other = self.protected.get(id(args[0]))
            if other is not None and name not in ("requires_grad_", "retain_grad"):
                raise NodeSpecError(
                    f"node {self.node!r}: in-place {name} on the value of node {other!r}, which"
                    " is already recorded (its log-probability or cost would no longer match);"
                    " compute a new tensor"
                )
        out = func(*args, **kwargs)
        if self._random:
            ins_r = [a for a in _tensors((args, kwargs)) if id(a) in self._random]
            if ins_r:
                op = next((self.mixed[id(a)] for a in ins_r if id(a) in self.mixed), None)
                if op is None and mixes_samples(name, args, kwargs, out, self.n, self._is_random):
                    op = name
                for t in _tensors(out):
                    self._keep.append(t)
                    self._random.add(id(t))
                    if op is not None:
                        self.mixed[id(t)] = op
        if torch.is_grad_enabled():
            ins = [t for t in _tensors((args, kwargs)) if t.requires_grad]
            if ins:
                outs = _tensors(out)
                if drops_gradient(outs) or name in _ESCAPES:
                    self.drops.append((name, ins))
        return out


def _dist_tensors(d: Any, depth: int = 0) -> list[Tensor]:
    out: list[Tensor] = []
    if depth > 4:
        return out
    for v in vars(d).values():
        if isinstance(v, Tensor):
            out.append(v)
        elif isinstance(v, Distribution):
            out += _dist_tensors(v, depth + 1)
    return out


def _needs_grad(x: Any) -> bool:
    return isinstance(x, Tensor) and x.requires_grad


def _live(x: Any) -> bool:
    return isinstance(x, Tensor) and _carries_grad(x)


def check_output(
    name: str, parents: tuple[str, ...], args: list[Any], out: Any, what: str = "output"
) -> None:
    """Check 1: parents carrying gradients, output carrying none."""
    grad_parents = [p for p, a in zip(parents, args, strict=True) if _needs_grad(a)]
    if grad_parents and not _live(out):
        raise Condition1Error(
            f"Condition 1 fails: node {name!r} drops the gradient of its parents {grad_parents}"
            f" (its {what} does not depend differentiably on them: a step such as (x > t),"
            " round, argmax or detach on an unblocked path); block the path with a stochastic"
            " node (a parent the function ignores should not be listed)"
        )


def _reached(out: Tensor, targets: list[Tensor], stop: set[int]) -> list[bool]:
    """Which ``targets`` the autograd graph of ``out`` reaches (not expanding ``stop`` nodes)."""
    keep = [t.grad_fn for t in targets]  # hold the Python objects so their ids stay valid
    fn_ids = {id(f): i for i, f in enumerate(keep) if f is not None}
    leaf_ids = {id(t): i for i, t in enumerate(targets) if t.grad_fn is None}
    hit = [False] * len(targets)
    seen: set[int] = set()
    stack = [out.grad_fn]
    while stack:
        fn = stack.pop()
        if fn is None or id(fn) in seen:
            continue
        seen.add(id(fn))
        if id(fn) in fn_ids:
            hit[fn_ids[id(fn)]] = True
            continue
        var = getattr(fn, "variable", None)
        if var is not None and id(var) in leaf_ids:
            hit[leaf_ids[id(var)]] = True
        if id(fn) in stop or type(fn) in ZERO_GRAD_FNS:
            continue
        stack.extend(f for f, _ in fn.next_functions)
    del keep
    return hit


def reaches(out: Tensor, targets: list[Tensor]) -> list[bool]:
    """Which ``targets`` (leaves or intermediate tensors) ``out`` depends on differentiably.

    Walks ``out``'s autograd graph; structurally zero derivatives (:data:`ZERO_GRAD_FNS`) are
    dead ends.
    """
    return _reached(out, targets, set())


def check_parents(
    name: str,
    parents: tuple[str, ...],
    args: list[Any],
    out: Tensor,
    stop: set[int],
    drops: list[tuple[str, list[Tensor]]] | None = None,
) -> None:
    """Check 2: every parent carrying a gradient reaches ``out``'s autograd graph.

    ``drops``: the ops a :class:`DropRecorder` recorded, to name the one that lost a parent.
    """
    pairs = [(p, a) for p, a in zip(parents, args, strict=True) if _needs_grad(a)]
    if not pairs or not _needs_grad(out):
        return
    hit = _reached(out, [a for _, a in pairs], stop - {id(a.grad_fn) for _, a in pairs})
    lost = [(p, a) for (p, a), h in zip(pairs, hit, strict=True) if not h]
    if lost:
        ops = [op for op, ins in drops or () if any(_behind(t, lost[0][1]) for t in ins)]
        via = f", at op {ops[0]!r}" if ops else ""
        raise Condition1Error(
            f"Condition 1 fails: node {name!r} drops the gradient of parent(s)"
            f" {[p for p, _ in lost]}{via} (its output does not depend differentiably on them: a"
            " step such as (x > t), round, argmax or detach on an unblocked path); block the path"
            " with a stochastic node (a parent the function ignores should not be listed)"
        )


def _behind(t: Tensor, parent: Tensor) -> bool:
    """``t`` is ``parent`` or computed from it (inside the node function)."""
    return t is parent or (t.requires_grad and _reached(t, [parent], set())[0])


def grad_leaves(roots: list[Tensor]) -> dict[int, Tensor]:
    """Leaf tensors requiring grad in the autograd history of ``roots`` (or roots themselves)."""
    found: dict[int, Tensor] = {}
    seen: set[int] = set()
    stack: list[Any] = []  # autograd graph nodes (torch.autograd.graph.Node) or None
    for r in roots:
        if r.grad_fn is None:
            if r.requires_grad:
                found[id(r)] = r
        else:
            stack.append(r.grad_fn)
    while stack:
        fn = stack.pop()
        if fn is None or id(fn) in seen:
            continue
        seen.add(id(fn))
        var = getattr(fn, "variable", None)
        if var is not None:
            found[id(var)] = var
        if type(fn) not in ZERO_GRAD_FNS:
            stack.extend(f for f, _ in fn.next_functions)
    return found


def check_drops(
    name: str, drops: list[tuple[str, list[Tensor]]], out: Any, names: dict[int, str]
) -> None:
    """Check 3: parameters behind a gradient-dropping op must still reach ``out``.

    Args:
        name: the node.
        drops: what a :class:`DropRecorder` recorded while the node function ran.
        out: the node's output (value or log-probability).
        names: input-node names by ``id`` of their tensors, for the message.
    """
    if not drops:
        return
    reached = grad_leaves(_tensors(out)) if _live(out) else {}
    for op, ins in drops:
        lost = [t for k, t in grad_leaves(ins).items() if k not in reached]
        if lost:
            what = [names.get(id(t), f"a captured tensor of shape {list(t.shape)}") for t in lost]
            raise Condition1Error(
                f"Condition 1 fails: in node {name!r}, torch op {op!r} drops the gradient of"
                f" {what}, which reach the node only through it (a step function on an"
                " unblocked path); block the path with a stochastic node or make the step"
                " differentiable"
            )


def _support_tensors(c: Any, depth: int = 0) -> list[Tensor]:
    if depth > 4 or not hasattr(c, "__dict__"):
        return []
    out: list[Tensor] = []
    for v in vars(c).values():
        if isinstance(v, Tensor):
            out.append(v)
        elif hasattr(v, "check"):  # a nested constraint (independent, transformed, ...)
            out += _support_tensors(v, depth + 1)
    return out


_FIXED_SUPPORT: set[type] = set()  # distribution types whose support holds no tensor


def check_support(what: str, dist: Distribution) -> None:
    """Refuse a score-function node whose support depends on a parameter.

    The score-function identity ``∇E[f] = E[f ∇log p]`` differentiates under the integral; when
    the support moves with θ (``Uniform(0, θ)``, ``Uniform(θ, θ + 1)``, ``Pareto(θ, ·)``) the
    boundary term is missing and the estimate is wrong (wrong sign, or 0). The pathwise
    derivative (``reparam=True``) of such a distribution is correct.
    """
    tp = type(dist)
    if tp in _FIXED_SUPPORT:
        return
    try:
        support = dist.support
    except NotImplementedError:
        return
    held = _support_tensors(support)
    if not held:  # bounds are Python numbers or absent: never a parameter for this type
        _FIXED_SUPPORT.add(tp)
        return
    bound = [t for t in held if t.requires_grad]
    if bound:
        raise NodeSpecError(
            f"{what}: the support of {type(dist).__name__} depends on parameters (bounds of"
            f" shape {list(bound[0].shape)} require grad); the score-function estimator misses"
            " the boundary term there. Use reparam=True (pathwise) or a support that does not"
            " move with θ"
        )
