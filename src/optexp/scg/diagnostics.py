"""Per-sample gradients and estimator statistics (mean, standard error, variance)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["EstimatorStats", "estimator_stats", "per_sample_gradients"]


def per_sample_gradients(per_sample: Tensor, param: Tensor) -> Tensor:
    """Jacobian of a vector ``per_sample`` (shape ``[n]``) w.r.t. ``param``: shape ``[n, *param]``.

    Uses the double-backward trick (forward mode from reverse mode): with ``u`` a dummy ``[n]``
    vector, ``g(u) = Jᵀu`` is linear in ``u`` and ``∂g_k/∂u = J[:, k]``; costs ``param.numel()``
    backward passes, not ``n``. ``per_sample`` must be differentiable twice (through ``u``).
    """
    u = torch.zeros_like(per_sample, requires_grad=True)
    (g,) = torch.autograd.grad(per_sample, param, grad_outputs=u, create_graph=True)
    g = g.reshape(-1)
    cols = [torch.autograd.grad(g[k], u, retain_graph=True)[0] for k in range(g.numel())]
    return torch.stack(cols, dim=-1).reshape(per_sample.shape[0], *param.shape).detach()


@dataclass(frozen=True)
class EstimatorStats:
    """Mean, standard error of the mean and per-sample variance of an estimator, per element."""

    mean: Tensor
    stderr: Tensor
    var: Tensor


def estimator_stats(samples: Tensor) -> EstimatorStats:
    """Statistics of i.i.d. estimates stacked along dim 0 (shape ``[n, ...]``)."""
    n = samples.shape[0]
    var = samples.var(dim=0, unbiased=True)
    return EstimatorStats(samples.mean(0), (var / n).sqrt(), var)
