"""Cost of the Adam value fit (issue #20): one Adam step's parts and whole fits, interleaved.

    python benchmarks/value_fit_cost.py [--states 2048] [--batch 128] [--epochs 10]

Times (this thread's CPU time, medians of interleaved repeats) on a 64-64 tanh V of an
11-dimensional observation (Hopper's):
  * one minibatch's forward and backward: autograd against :func:`fused_mse_gradient`;
  * one Adam step: ``torch.optim.Adam`` per tensor (the old default), ``foreach`` (the
    default now) and ``fused`` (changes rounding; not used);
  * whole fits: the old path (autograd, per-tensor Adam), the default, and the default with
    the fused Adam, with the ratio old ÷ each.
"""

from __future__ import annotations

import argparse
import copy
import os
import statistics
import time
from collections.abc import Callable

import torch

from optexp.models.values import ValueFitter, ValueFunction, fused_mse_gradient


def _interleaved(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, f in fns.items():
            t0 = time.thread_time()
            f()
            out[k].append(time.thread_time() - t0)
    return {k: v[max(1, repeats // 10) :] for k, v in out.items()}  # drop warm-up


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--states", type=int, default=2048)
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=400, help="for the per-step parts")
    ap.add_argument("--fits", type=int, default=25)
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    vf = ValueFunction(11, hidden=(64, 64))
    g = torch.Generator().manual_seed(1)
    obs = torch.randn(args.states, 11, generator=g)
    targets = torch.randn(args.states, generator=g)
    med = statistics.median
    print(f"load average {os.getloadavg()[0]:.1f}")

    o, t = obs[: args.batch], targets[: args.batch]
    params = list(vf.parameters())
    fused = fused_mse_gradient(vf)
    assert fused is not None

    def autograd() -> None:
        loss = (vf(o) - t).pow(2).mean()
        for p in params:
            p.grad = None
        loss.backward()

    autograd()
    adams = {
        k: torch.optim.Adam(params, lr=1e-9, **kw)
        for k, kw in (("per tensor", {"foreach": False}), ("foreach", {"foreach": True}))
    }
    adams["fused"] = torch.optim.Adam(params, lr=1e-9, fused=True)
    parts: dict[str, Callable[[], object]] = {
        "forward+backward: autograd": autograd,
        "forward+backward: fused_mse_gradient": lambda: fused(o, t),
    }
    for k, opt in adams.items():
        parts[f"Adam step: {k}"] = opt.step
    print(f"one minibatch of {args.batch} (µs, CPU time, median of {args.repeats} interleaved):")
    for k, v in _interleaved(parts, args.repeats).items():
        print(f"  {k:40s} {med(v) * 1e6:7.0f}")

    def fitter(kind: str) -> ValueFitter:
        m = copy.deepcopy(vf)
        f = ValueFitter(m, method="adam", iters=args.epochs, batch_size=args.batch, lr=1e-3)
        if kind == "old":
            f._fused_gradient = None
            f.optimizer = torch.optim.Adam(m.parameters(), lr=1e-3, foreach=False)
        elif kind == "fused Adam":
            f.optimizer = torch.optim.Adam(m.parameters(), lr=1e-3, fused=True)
        return f

    fits = {k: fitter(k) for k in ("old", "default", "fused Adam")}
    times = _interleaved({k: (lambda f=f: f.fit(obs, targets)) for k, f in fits.items()}, args.fits)
    steps = args.epochs * -(-args.states // args.batch)
    print(f"whole fits ({steps} Adam steps on {args.states} states; median of {args.fits}):")
    for k, v in times.items():
        ratio = med(a / b for a, b in zip(times["old"], v, strict=True))
        per_step = med(v) / steps * 1e6
        print(f"  {k:12s} {med(v) * 1e3:7.1f} ms  {per_step:5.0f} µs/step  old ÷ this {ratio:.2f}")
    print(f"load average at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
