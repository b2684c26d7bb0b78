"""Cost of the two front ends against a hand-written REINFORCE surrogate, n = 1024.

One gradient step of a contextual bandit: contexts ``u [n, 8]``, a policy MLP 8-32-4 (tanh),
``a ~ Categorical(logits = net(u))``, cost ``c = table[a] · (1 + u_0)``. Three ways of writing the
step, each ``zero_grad → sample → surrogate → backward``:

* hand-written: ``(log π(a|u) · c).mean() + c.mean()`` (Eq. 44 with one step);
* explicit :class:`optexp.scg.Graph` (built once, sampled every step);
* ``scg.trace()`` ("auto": provenance tracking).

The three are timed in interleaved rounds in one process (1 torch thread); we report the median
per variant and the median over rounds of the per-round ratio to the hand-written step (paired:
both saw the same machine load). Times are CPU time of this process (``time.process_time``), so
that other processes on a shared machine do not count (1 thread: every op runs in this one).
The three gradients are checked to agree on the same draws first.
Run: ``PYTHONPATH=src python benchmarks/scg/frontend_overhead.py``.
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

import torch
from torch import nn
from torch.distributions import Categorical

from optexp import scg


def problem(n: int) -> tuple[nn.Module, list[nn.Parameter], torch.Tensor, torch.Tensor, Any]:
    """The benchmark's REINFORCE problem (seeded): a 8-32-4 tanh policy over ``n`` contexts
    ``u [n, 8]``, cost ``table[a]·(1 + u₀)``, and its hand-written one-step surrogate."""
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(8, 32), nn.Tanh(), nn.Linear(32, 4))
    params = list(net.parameters())
    table = torch.tensor([1.0, -0.5, 2.0, 0.3])
    u = torch.randn(n, 8)

    def hand() -> None:
        for p in params:
            p.grad = None
        dist = Categorical(logits=net(u))
        a = dist.sample()
        c = table[a] * (1.0 + u[:, 0])
        ((dist.log_prob(a) * c).mean() + c.mean()).backward()  # Eq. (44), one step

    return net, params, table, u, hand


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--steps", type=int, default=20, help="steps per variant per round")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    n = args.n
    net, params, table, u, hand = problem(n)

    g = scg.Graph()
    ui = g.input("u", u, batched=True)
    a_node = g.stochastic("a", lambda u: Categorical(logits=net(u)), ui)
    g.cost("c", lambda a, u: table[a] * (1.0 + u[:, 0]), a_node, ui)

    def graph() -> None:
        for p in params:
            p.grad = None
        g.sample(n=n).surrogate().backward()

    def traced() -> None:
        for p in params:
            p.grad = None
        with scg.trace() as t:
            a = scg.sample("a", Categorical(logits=net(u)))
            scg.cost("c", table[a] * (1.0 + u[:, 0]))
        t.surrogate().backward()

    variants = {"hand-written": hand, "scg.Graph": graph, "scg.trace": traced}
    grads = {}
    for name, step in variants.items():  # same draws: the three gradients must agree
        torch.manual_seed(123)
        step()
        grads[name] = torch.cat([p.grad.reshape(-1) for p in params])  # type: ignore[union-attr]
    for gr in grads.values():
        torch.testing.assert_close(gr, grads["hand-written"], rtol=1e-5, atol=1e-6)
    times: dict[str, list[float]] = {k: [] for k in variants}
    ratios: dict[str, list[float]] = {k: [] for k in variants}
    for r in range(args.rounds + 1):
        medians = {}
        for name, step in variants.items():
            ts = []
            for _ in range(args.steps):
                t0 = time.process_time()
                step()
                ts.append(time.process_time() - t0)
            medians[name] = statistics.median(ts)
            if r:  # round 0 warms up
                times[name].extend(ts)
        if r:  # paired within a round: both variants saw the same machine load
            for name in variants:
                ratios[name].append(medians[name] / medians["hand-written"])
    for name, ts in times.items():
        print(
            f"{name:13s} {1e3 * statistics.median(ts):.3f} ms CPU per step (median of {len(ts)}),"
            f" ratio to hand-written: median over {args.rounds} rounds"
            f" {statistics.median(ratios[name]):.3f}"
            f" (quartiles {statistics.quantiles(ratios[name], n=4)[0]:.3f}-"
            f"{statistics.quantiles(ratios[name], n=4)[2]:.3f})"
        )


if __name__ == "__main__":
    main()
