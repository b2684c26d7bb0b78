"""Two versions of optexp.scg in one process: the front ends' cost before and after a change.

The benchmark of ``frontend_overhead.py`` (contextual bandit, n = 1024, MLP 8-32-4, one step =
zero_grad, sample, surrogate, backward), run for a hand-written surrogate and for ``scg.trace()``
and ``scg.Graph`` of both versions, interleaved in rounds of 20 steps (CPU time, 1 thread); the
ratio to the hand-written step is paired within each round. The old version is a copy of its
``src/optexp/scg`` folder imported as the package ``scg_old`` (it imports only ``optexp.errors``
of optexp)::

    mkdir -p /tmp/old && git archive COMMIT src/optexp/scg | tar -x -C /tmp/old
    mv /tmp/old/src/optexp/scg /tmp/old/scg_old
    PYTHONPATH=src python benchmarks/scg/trace_before_after.py --old /tmp/old --rounds 30
"""

from __future__ import annotations

import argparse
import importlib
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch.distributions import Categorical

from optexp import scg

sys.path.insert(0, str(Path(__file__).parent))
from frontend_overhead import problem


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--old", required=True, help="folder that holds the package scg_old")
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--n", type=int, default=1024)
    args = ap.parse_args()
    sys.path.insert(0, args.old)
    old = importlib.import_module("scg_old")
    torch.set_num_threads(1)
    n = args.n
    net, params, table, u, hand = problem(n)

    def traced(lib: Any) -> Callable[[], None]:
        def step() -> None:
            for p in params:
                p.grad = None
            with lib.trace() as t:
                a = lib.sample("a", Categorical(logits=net(u)))
                lib.cost("c", table[a] * (1.0 + u[:, 0]))
            t.surrogate().backward()

        return step

    def graph(lib: Any) -> Callable[[], None]:
        g = lib.Graph()
        ui = g.input("u", u, batched=True)
        a_node = g.stochastic("a", lambda u: Categorical(logits=net(u)), ui)
        g.cost("c", lambda a, u: table[a] * (1.0 + u[:, 0]), a_node, ui)

        def step() -> None:
            for p in params:
                p.grad = None
            g.sample(n=n).surrogate().backward()

        return step

    variants = {
        "hand-written": hand,
        "trace, old": traced(old),
        "trace, new": traced(scg),
        "Graph, old": graph(old),
        "Graph, new": graph(scg),
    }
    ratios: dict[str, list[float]] = {k: [] for k in variants}
    for r in range(args.rounds + 1):
        med = {}
        for k, step in variants.items():
            ts = []
            for _ in range(20):
                t0 = time.process_time()
                step()
                ts.append(time.process_time() - t0)
            med[k] = statistics.median(ts)
        if r:  # round 0 warms up
            for k in variants:
                ratios[k].append(med[k] / med["hand-written"])
    for k, rs in ratios.items():
        q = statistics.quantiles(rs, n=4)
        print(
            f"{k:13s} ratio to hand-written {statistics.median(rs):.3f}"
            f" (quartiles {q[0]:.3f}-{q[2]:.3f})"
        )


if __name__ == "__main__":
    main()
