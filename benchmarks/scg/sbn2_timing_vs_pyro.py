"""Time per gradient step on the two-layer SBN (200-200), optexp.scg vs Pyro TraceGraph_ELBO.

Same protocol as ``nvil_vs_pyro.py`` (data, minibatch 100, Adam 3e-4, one particle), with and
without NVIL baselines (decaying average + neural baseline of each layer's input), the
libraries interleaved in rounds. A third variant, without baselines, is the same estimator
written by hand with the same torch.distributions calls (validation on, as in both libraries)
and the same Adam: the floor that no SCG library can go below, so that the ratio of optexp.scg's
own overhead and the ratio to Pyro that is reachable at all are both measured in the same run.
Run: ``python benchmarks/scg/sbn2_timing_vs_pyro.py [--threads 2]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from typing import Any

import torch
from torch import Tensor
from torch.distributions import Bernoulli

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "..", "examples"))

import pyro  # noqa: E402
import pyro.distributions as pdist  # noqa: E402
from nvil import SBN, BaselineMLP, NVILTrainer, load_digits  # noqa: E402
from pyro.infer import SVI, TraceGraph_ELBO  # noqa: E402


class PyroSBN2:
    def __init__(self, model: SBN, use_b: bool) -> None:
        pyro.clear_param_store()
        self.sbn = model
        self.b1 = BaselineMLP(784) if use_b else None
        self.b2 = BaselineMLP(200) if use_b else None
        self.svi = SVI(self.model, self.guide, pyro.optim.Adam({"lr": 3e-4}), TraceGraph_ELBO())

    def model(self, x: Tensor) -> None:
        pyro.module("sbn", self.sbn)
        B = x.shape[0]
        with pyro.plate("data", B):
            h2 = pyro.sample(
                "h2", pdist.Bernoulli(logits=self.sbn.prior.expand(B, 200)).to_event(1)
            )
            h1 = pyro.sample("h1", pdist.Bernoulli(logits=self.sbn.gen[1](h2)).to_event(1))
            pyro.sample("x", pdist.Bernoulli(logits=self.sbn.gen[0](h1)).to_event(1), obs=x)

    def _infer(self, net: BaselineMLP | None, name: str, inp: Tensor) -> dict:
        if net is None:
            return {}
        pyro.module(name, net)
        return {
            "baseline": {
                "nn_baseline": net,
                "nn_baseline_input": inp,
                "use_decaying_avg_baseline": True,
                "baseline_beta": 0.9,
            }
        }

    def guide(self, x: Tensor) -> None:
        pyro.module("sbn", self.sbn)
        with pyro.plate("data", x.shape[0]):
            h1 = pyro.sample(
                "h1",
                pdist.Bernoulli(logits=self.sbn.inf[0](x)).to_event(1),
                infer=self._infer(self.b1, "b1", x),
            )
            pyro.sample(
                "h2",
                pdist.Bernoulli(logits=self.sbn.inf[1](h1)).to_event(1),
                infer=self._infer(self.b2, "b2", h1),
            )

    def step(self, x: Tensor) -> float:
        return self.svi.step(x)


class HandSBN2:
    """Eq. (42)-(43) by hand: two score-function layers, Q̂_1 = r_1 + r_2, Q̂_2 = r_2."""

    def __init__(self, model: SBN) -> None:
        self.m = model
        self.opt = torch.optim.Adam(model.parameters(), lr=3e-4)

    def step(self, x: Tensor) -> float:
        m = self.m
        q1 = Bernoulli(logits=m.inf[0](x))
        h1 = q1.sample()
        q2 = Bernoulli(logits=m.inf[1](h1))
        h2 = q2.sample()
        lq1, lq2 = q1.log_prob(h1).sum(-1), q2.log_prob(h2).sum(-1)
        lp1 = Bernoulli(logits=m.gen[0](h1)).log_prob(x).sum(-1)
        lp2 = Bernoulli(logits=m.gen[1](h2)).log_prob(h1).sum(-1)
        lp2 = lp2 + Bernoulli(logits=m.prior).log_prob(h2).sum(-1)
        r1, r2 = lq1 - lp1, lq2 - lp2
        q_hat1, q_hat2 = (r1 + r2).detach(), r2.detach()
        loss = (r1 + r2 + lq1 * q_hat1 + lq2 * q_hat2).mean()  # Corollary 1
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        return float(loss.detach())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    train_x, _ = load_digits()
    for use_b in (False, True):
        torch.manual_seed(0)
        ours = NVILTrainer(SBN((784, 200, 200), data_mean=train_x.mean(0)), use_b)
        torch.manual_seed(0)
        pyr = PyroSBN2(SBN((784, 200, 200), data_mean=train_x.mean(0)), use_b)
        libs: list[tuple[str, Any]] = [("ours", ours), ("pyro", pyr)]
        if not use_b:
            torch.manual_seed(0)
            libs.append(("hand", HandSBN2(SBN((784, 200, 200), data_mean=train_x.mean(0)))))
        times: dict[str, list[float]] = {k: [] for k, _ in libs}
        gen = torch.Generator().manual_seed(0)
        for r in range(args.rounds):
            for name, lib in libs:
                for _ in range(args.steps):
                    x = train_x[torch.randint(0, 4000, (100,), generator=gen)]
                    t0 = time.perf_counter()
                    lib.step(x)
                    if r:
                        times[name].append(time.perf_counter() - t0)
        o, p = (1e3 * statistics.median(times[k]) for k in ("ours", "pyro"))
        line = (
            f"SBN 200-200, baselines={use_b}: optexp.scg {o:.2f} ms, Pyro {p:.2f} ms,"
            f" ratio {o / p:.2f}"
        )
        if "hand" in times:
            h = 1e3 * statistics.median(times["hand"])
            line += f"; hand-written {h:.2f} ms (ratio to Pyro {h / p:.2f}"
            line += f", optexp.scg / hand-written {o / h:.2f})"
        print(line, flush=True)


if __name__ == "__main__":
    main()
