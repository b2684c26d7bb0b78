"""CMA-ES's search σ on a slope that ends in a plateau (the cart-pole's return cap): does the
``cma`` package itself grow σ there, as optexp's cma runs show (1.0 to about 8 on the cart-pole)?

Runs pycma alone (no optexp) on R(x) = min(1000, max(0, 100 x_0)) in 5 dimensions with
optexp's settings (popsize 50, σ0 1, minimizing −R), and for comparison on a constant fitness
(every candidate tied from the start). Prints the search std (σ · mean √diag C, optexp's
``search_std_mean``) and the fraction of candidates at the cap. Seconds on one core:

    python benchmarks/cma_sigma.py
"""

from __future__ import annotations

import cma
import numpy as np


def run(fitness: str, seed: int, iters: int = 40, dim: int = 5) -> list[tuple[int, float, float]]:
    es = cma.CMAEvolutionStrategy(np.zeros(dim), 1.0, {"popsize": 50, "seed": seed, "verbose": -9})
    out = []
    for it in range(iters):
        X = np.array(es.ask())
        R = (
            np.minimum(1000, np.maximum(0, 100 * X[:, 0]))
            if fitness == "capped slope"
            else 0 * X[:, 0]
        )
        es.tell(list(X), list(-R))  # cma minimizes, as optexp's CMAES.learn
        std = float(es.sigma * np.mean(np.sqrt(es.sm.variances)))
        out.append((it, std, float((R == 1000).mean())))
    return out


if __name__ == "__main__":
    for fitness in ("capped slope", "constant"):
        for seed in (1, 2, 3):
            rows = run(fitness, seed)
            shown = ", ".join(f"it {i}: std {s:.2f} at cap {c:.2f}" for i, s, c in rows[::8])
            print(f"{fitness}, seed {seed}: {shown}")
