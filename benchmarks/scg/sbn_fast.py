"""NVIL on the sigmoid belief network, with the model code written for speed (same estimator).

``examples/nvil.py`` writes every Bernoulli log-probability as a ``torch.distributions.Bernoulli``
object (argument and sample validation, broadcasting) and uses torch's default (per-tensor) Adam.
Here the same graph (Eq. 42-43, one score-function node per layer, Q̂_l = Σ_{k ≥ l} r_k, the
same baselines) is written with what both the library and a hand-written step spend their time
on made cheaper:

* the generative log-probabilities in closed form, ``log Bern(v; σ(l)) = v·l − softplus(l)``
  summed over units: for the prior a mat-vec ``h @ b − Σ softplus(b)``, for ``p(h_{l−1} | h_l)``
  ``Σ v·l − softplus(l)`` (the value of ``−binary_cross_entropy_with_logits``; no distribution
  object, no validation of data that are binary by construction);
* the inference network's distribution ``q`` is still a ``torch.distributions.Bernoulli`` (the
  library samples and scores it), built with ``validate_args=False`` (its samples are the
  library's own draws, whose support needs no check) and drawn as ``U < p`` with ``U`` uniform
  (:class:`UniformBernoulli`; ``torch.bernoulli`` with a probability tensor is about 3× slower on
  CPU);
* Adam with ``fused=True`` (one kernel over all parameters instead of a dozen ops per tensor;
  the same update rule).

The estimator is unchanged: on the same draws the gradient equals ``examples/nvil.py``'s to
float32 rounding (``tests/scg/test_scg_sbn_fast.py``).
"""

from __future__ import annotations

import os
import sys

import torch
from torch import Tensor
from torch.distributions import Bernoulli
from torch.nn import functional as nnf

from optexp import scg

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "..", "examples"))

from nvil import SBN, BaselineMLP  # noqa: E402

__all__ = [
    "FastNVILTrainer",
    "HandFastNVIL",
    "UniformBernoulli",
    "build_fast_graph",
    "log_bernoulli",
]


class UniformBernoulli(Bernoulli):
    """``Bernoulli`` whose ``sample()`` is ``1[U < p]``, ``U ~ Uniform[0, 1)``: the same law.

    ``P(U < p) = p`` up to the float32 grid of ``torch.rand`` (2⁻²⁴); log-probabilities,
    entropy and everything else are ``Bernoulli``'s.
    """

    def sample(self, sample_shape: torch.Size = torch.Size()) -> Tensor:  # noqa: B008
        shape = self._extended_shape(sample_shape)
        with torch.no_grad():
            p = self.probs.expand(shape)
            return (torch.rand(shape, dtype=p.dtype, device=p.device) < p).to(p.dtype)


def log_bernoulli(logits: Tensor, value: Tensor) -> Tensor:
    """``Σ_j log Bern(value_j; σ(logits_j))`` over the last dimension: ``[B, d] → [B]``.

    ``v·l − softplus(l) = −BCE_with_logits(l, v)``: torch's one fused kernel, forward and
    backward, instead of the three-op form (faster on ``[100, 784]`` in a one-off timing of
    2026-12-18, not kept as a benchmark; BENCHMARKS.md's step ratios are the measured effect).
    """
    return -nnf.binary_cross_entropy_with_logits(logits, value, reduction="none").sum(-1)


def build_fast_graph(
    model: SBN, x: Tensor, baselines: list[BaselineMLP] | None
) -> tuple[scg.Graph, list[scg.Baseline]]:
    """The NVIL graph of ``examples/nvil.py``'s ``build_graph`` (Figure 13, left), fast form."""
    g = scg.Graph()
    hs = [g.input("x", x, batched=True)]
    bls: list[scg.Baseline] = []
    for k in range(1, model.layers + 1):
        base = None
        if baselines is not None:
            base = scg.LearnedBaseline(baselines[k - 1], hs[-1])  # Theorem 2: reads h_{k−1}
            bls.append(base)
        lin = model.inf[k - 1]
        h = g.stochastic(
            f"h{k}",
            (lambda b, lin=lin: UniformBernoulli(logits=lin(b), validate_args=False)),
            hs[-1],
            baseline=base,
        )
        hs.append(h)
    for k in range(1, model.layers + 1):
        lq = g.log_prob(f"log_q{k}", hs[k])
        gen, top = model.gen[k - 1], k == model.layers

        def r(below: Tensor, h: Tensor, lq: Tensor, gen=gen, top: bool = top) -> Tensor:
            # r_k = −log p(h_{k−1} | h_k) + log q(h_k | h_{k−1}) (− log p(h_L) on top), Eq. (42)
            lp = log_bernoulli(gen(h), below)
            if top:
                b = model.prior
                lp = lp + (h @ b - nnf.softplus(b).sum())  # log p(h_L), the same Bernoulli sum
            return lq - lp

        g.cost(f"r{k}", r, hs[k - 1], hs[k], lq)
    return g, bls


class FastNVILTrainer:
    """``examples/nvil.py``'s ``NVILTrainer`` with the fast graph and fused Adam."""

    def __init__(self, model: SBN, use_baselines: bool, lr: float = 3e-4) -> None:
        self.model = model
        self.nets = (
            [BaselineMLP(model.sizes[k - 1]) for k in range(1, model.layers + 1)]
            if use_baselines
            else None
        )
        self.graph, self.bls = build_fast_graph(model, torch.zeros(1, model.sizes[0]), self.nets)
        params = list(model.parameters())
        if self.nets:
            params += [p for n in self.nets for p in n.parameters()]
        self.opt = torch.optim.Adam(params, lr=lr, fused=True)

    def step(self, x: Tensor) -> float:
        self.graph.set_value("x", x)
        s = self.graph.sample()
        loss = s.surrogate()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        return float(s.costs.detach().mean())


class HandFastNVIL:
    """The same estimator without baselines written by hand with the same fast model code.

    Eq. (42)-(43): ``L = mean[Σ_l r_l + Σ_l log q(h_l | h_{l−1}) · Q̂_l]``, ``Q̂_l = Σ_{k ≥ l} r_k``
    (Corollary 1); the floor under any SCG library's step on this model.
    """

    def __init__(self, model: SBN, use_baselines: bool = False, lr: float = 3e-4) -> None:
        if use_baselines:
            raise ValueError("HandFastNVIL has no baselines; use FastNVILTrainer")
        self.model = model
        self.opt = torch.optim.Adam(model.parameters(), lr=lr, fused=True)

    def loss(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``(surrogate, Σ_l r_l per sample [B])`` of one draw for the minibatch ``x``."""
        m = self.model
        hs, lqs = [x], []
        for k in range(1, m.layers + 1):
            logits = m.inf[k - 1](hs[-1])
            with torch.no_grad():
                h = (torch.rand_like(logits) < torch.sigmoid(logits)).to(logits.dtype)
            lqs.append(log_bernoulli(logits, h))
            hs.append(h)
        rs = []
        for k in range(1, m.layers + 1):
            lp = log_bernoulli(m.gen[k - 1](hs[k]), hs[k - 1])
            if k == m.layers:
                lp = lp + (hs[k] @ m.prior - nnf.softplus(m.prior).sum())
            rs.append(lqs[k - 1] - lp)  # r_k, Eq. (42)
        total = rs[0] if len(rs) == 1 else torch.stack(rs).sum(0)
        loss, q_hat = total, torch.zeros_like(total)
        for k in reversed(range(m.layers)):
            q_hat = q_hat + rs[k].detach()  # Q̂_k: the costs of layers ≥ k (Eq. 43)
            loss = loss + lqs[k] * q_hat  # Corollary 1
        return loss.mean(), total.detach()

    def step(self, x: Tensor) -> float:
        loss, total = self.loss(x)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        return float(total.mean())
