"""Cost of the tracing front end: one NVIL SBN-200 step, explicit Graph vs ``scg.trace()``.

Run: ``python benchmarks/scg/trace_overhead.py`` (1 thread, the three variants interleaved).
"""

from __future__ import annotations

import os
import statistics
import sys
import time

import torch
from torch.distributions import Bernoulli

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "..", "examples"))

from nvil import SBN, NVILTrainer, load_digits  # noqa: E402

from optexp import scg  # noqa: E402


def main() -> None:
    torch.set_num_threads(1)
    train_x, _ = load_digits()
    torch.manual_seed(0)
    model = SBN((784, 200), data_mean=train_x.mean(0))
    explicit = NVILTrainer(model, use_baselines=False)
    opt = torch.optim.Adam(model.parameters(), lr=3e-4)

    def traced(x: torch.Tensor, mode: str) -> None:
        with scg.trace(mode) as t:
            q = model.q(1, x)
            h = scg.sample("h", q)
            lp = Bernoulli(logits=model.gen[0](h)).log_prob(x).sum(-1)
            lp = lp + Bernoulli(logits=model.prior).log_prob(h).sum(-1)
            scg.cost("r", q.log_prob(h).sum(-1) - lp)
        opt.zero_grad()
        t.surrogate().backward()
        opt.step()

    variants = {
        "explicit Graph": explicit.step,
        "trace('auto')": lambda x: traced(x, "auto"),
        "trace('time')": lambda x: traced(x, "time"),
    }
    times: dict[str, list[float]] = {k: [] for k in variants}
    gen = torch.Generator().manual_seed(0)
    for r in range(6):
        for name, step in variants.items():
            for _ in range(50):
                x = train_x[torch.randint(0, 4000, (100,), generator=gen)]
                t0 = time.perf_counter()
                step(x)
                if r:
                    times[name].append(time.perf_counter() - t0)
    for name, ts in times.items():
        print(f"{name:16s} {1e3 * statistics.median(ts):.2f} ms per step (median of {len(ts)})")


if __name__ == "__main__":
    main()
