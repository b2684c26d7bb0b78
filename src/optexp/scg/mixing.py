"""Which torch ops mix the samples of a batch (the leading, sample dimension).

Both front ends treat the leading dimension of per-sample values as ``n`` independent samples:
sample ``i``'s score term is multiplied by sample ``i``'s costs only (Corollary 1 per sample).
An op whose output row ``i`` reads rows ``j ≠ i`` of a per-sample input (``x.mean()``,
``x − x.mean(0)``, ``x.sort(0)``, ``x[perm]``, ``K @ x``) couples the samples, and the score terms
would then miss the costs that sample ``i`` influences in other rows.

The rule, from the op's shapes and arguments only (no per-element bookkeeping):

* the output's leading size differs from the per-sample input's ``n`` (reductions over the sample
  dimension or over everything, transposes, ``cat`` / ``stack`` along it, boolean filtering); or
* the op's ``dim`` / ``dims`` argument names the sample dimension (``cumsum(0)``, ``sort(0)``,
  ``flip(0)``, ``roll(·, 0)``, ``softmax(0)``, ``index_select(0, ·)``, ``gather(0, ·)``); or
* a tensor or list index in the first position of ``x[...]`` (a permutation or selection of
  samples); or
* a matrix product that contracts the sample dimension of its second operand (``K @ x``).

Not seen: ops that mix rows while keeping the leading size and naming no dimension, such as
``einsum("ij,jk->ik", K, x)`` or a custom C++ op (documented in ``docs/scg.md``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from torch import Tensor

__all__ = ["NAMED_OPS", "mixes_samples"]

# Ops with a dimension argument and the position of that argument (after the tensor itself).
_DIM_POS: dict[str, int] = {
    "cumsum": 1, "cumprod": 1, "cummax": 1, "cummin": 1, "logcumsumexp": 1, "sort": 1,
    "argsort": 1, "flip": 1, "roll": 2, "softmax": 1, "log_softmax": 1, "topk": 2, "kthvalue": 2,
    "median": 1, "nanmedian": 1, "mode": 1, "diff": 2, "index_select": 1, "gather": 1,
    "scatter": 1, "scatter_add": 1, "scatter_reduce": 1, "index_add": 1, "index_copy": 1,
    "index_fill": 1, "take_along_dim": 2, "renorm": 2, "cross": 2, "normalize": 2,
}  # fmt: skip
_MATMUL = frozenset({"matmul", "mm", "__matmul__", "__rmatmul__", "bmm", "dot", "inner", "mv"})
_SPECIAL = frozenset({*_DIM_POS, *(k + "_" for k in _DIM_POS), "__getitem__", *_MATMUL})
# ops that may mix samples while keeping the leading size (the rest: only if it changes)
NAMED_OPS = _SPECIAL


def _names_dim0(value: Any, ndim: int) -> bool:
    if isinstance(value, bool):
        return False
    if isinstance(value, int):
        return ndim > 0 and value % ndim == 0
    if isinstance(value, (list, tuple)):
        return any(_names_dim0(v, ndim) for v in value)
    return False


def mixes_samples(
    name: str, args: tuple, kwargs: dict, out: Any, n: int, per_sample: Callable[[Any], bool]
) -> bool:
    """Whether op ``name`` (called as ``name(*args, **kwargs)``, giving ``out``) mixes samples.

    Args:
        name: the op's ``__name__``.
        args, kwargs: its arguments.
        out: its result (a tensor, or a tuple of tensors for ``max`` / ``sort`` ...).
        n: the number of samples (leading size of per-sample values).
        per_sample: whether an argument is a per-sample value (computed from per-sample draws).
    """
    first = out[0] if isinstance(out, (tuple, list)) and out else out
    if (  # fast paths: the samples stay in place
        isinstance(first, Tensor)
        and first.dim() > 0
        and first.shape[0] == n
        and "dim" not in kwargs
        and "dims" not in kwargs
    ):
        if name not in _SPECIAL:  # an elementwise op
            return False
        if name == "__getitem__" and not per_sample(args[0]):
            return False  # table[a]: row i reads only a's row i (the rule below says the same)
    inputs = [a for a in args if isinstance(a, Tensor) and per_sample(a)]
    for v in args:
        if isinstance(v, (list, tuple)):
            inputs += [a for a in v if isinstance(a, Tensor) and per_sample(a)]
    rows = [a for a in inputs if a.dim() > 0 and a.shape[0] == n]
    if not rows:
        return False  # already pooled (or reshaped): the mark it got then is carried on
    if isinstance(first, Tensor) and (first.dim() == 0 or first.shape[0] != n):
        return True
    if not any(args[0] is a for a in rows):  # e.g. table[a]: a gather by per-sample indices
        return _matmul_right(name, args, rows)
    ndim = args[0].dim()
    for key in ("dim", "dims"):
        if key in kwargs and _names_dim0(kwargs[key], ndim):
            return True
    pos = _DIM_POS.get(name.rstrip("_"))
    if pos is not None and len(args) > pos and _names_dim0(args[pos], ndim):
        return True
    if name == "__getitem__" and len(args) > 1:
        idx = args[1]
        head = idx[0] if isinstance(idx, tuple) and idx else idx
        if isinstance(head, (Tensor, list)):
            return True
    return _matmul_right(name, args, rows)


def _matmul_right(name: str, args: tuple, rows: list[Tensor]) -> bool:
    """``K @ x`` with a per-sample ``x`` of shape ``[n]`` or ``[n, k]`` contracts the samples."""
    if name in _MATMUL and len(args) > 1:
        right = args[1]
        return isinstance(right, Tensor) and any(right is a for a in rows) and right.dim() <= 2
    return False
