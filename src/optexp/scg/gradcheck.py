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
from torch.overrides import TorchFunctionMode

from .errors import Condition1Error

__all__ = ["DropRecorder", "check_drops", "check_output", "check_parents", "grad_leaves"]

_ESCAPES = frozenset({"item", "tolist", "numpy", "__float__", "__int__", "__bool__", "__index__"})


def _tensors(obj: Any) -> list[Tensor]:
    if isinstance(obj, Tensor):
        return [obj]
    if isinstance(obj, list | tuple):
        return [t for o in obj for t in _tensors(o)]
    if isinstance(obj, dict):
        return _tensors(list(obj.values()))
    return []


class DropRecorder(TorchFunctionMode):
    """Records ops that take a tensor carrying a gradient and return none that carries one."""

    def __init__(self) -> None:
        super().__init__()
        self.drops: list[tuple[str, list[Tensor]]] = []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        if torch.is_grad_enabled():
            ins = [t for t in _tensors((args, kwargs)) if t.requires_grad]
            if ins:
                name = getattr(func, "__name__", repr(func))
                outs = _tensors(out)
                if (outs and not any(t.requires_grad for t in outs)) or name in _ESCAPES:
                    self.drops.append((name, ins))
        return out


def _needs_grad(x: Any) -> bool:
    return isinstance(x, Tensor) and x.requires_grad


def check_output(
    name: str, parents: tuple[str, ...], args: list[Any], out: Any, what: str = "output"
) -> None:
    """Check 1: parents carrying gradients, output carrying none."""
    grad_parents = [p for p, a in zip(parents, args, strict=True) if _needs_grad(a)]
    if grad_parents and not _needs_grad(out):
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
        if id(fn) in stop:
            continue
        stack.extend(f for f, _ in fn.next_functions)
    del keep
    return hit


def check_parents(
    name: str, parents: tuple[str, ...], args: list[Any], out: Tensor, stop: set[int]
) -> None:
    """Check 2: every parent carrying a gradient reaches ``out``'s autograd graph."""
    pairs = [(p, a) for p, a in zip(parents, args, strict=True) if _needs_grad(a)]
    if not pairs or not _needs_grad(out):
        return
    hit = _reached(out, [a for _, a in pairs], stop - {id(a.grad_fn) for _, a in pairs})
    lost = [p for (p, _), h in zip(pairs, hit, strict=True) if not h]
    if lost:
        raise Condition1Error(
            f"Condition 1 fails: node {name!r} drops the gradient of parent(s) {lost} (its"
            " output does not depend differentiably on them: a step such as (x > t), round,"
            " argmax or detach on an unblocked path); block the path with a stochastic node (a"
            " parent the function ignores should not be listed)"
        )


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
    reached = grad_leaves(_tensors(out)) if _needs_grad(out) else {}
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
