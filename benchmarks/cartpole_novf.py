"""Does the value function help on the cart-pole? "No VF" (sec. 4.6.3's time-dependent baseline)
against GAE with a fitted V, in Figure 8's small-scale setup (γ = 0.99, 5 × 1000-step batches,
return after 20 iterations), reusing that grid's finished cells where they exist.

    python benchmarks/cartpole_novf.py --out benchmarks/out/figure8-small --seeds 5
"""

from __future__ import annotations

import argparse

from optexp.experiments import figure8
from optexp.experiments.grid import Cell, collect, mean_se, run_grid, value_at


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="benchmarks/out/figure8-small")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--iters", type=int, default=figure8.DEFAULT_ITERS)
    args = ap.parse_args()
    gamma = figure8.CURVE_GAMMA
    cells = []
    for s in range(args.seeds):
        for lam in (0.0, 0.96, 1.0):
            cfg = figure8.cell_config(gamma, lam, iters=args.iters, envs=5)
            cells.append(Cell(figure8.TASK, figure8.setting(gamma, lam), s, cfg))
        novf = figure8.cell_config(gamma, 1.0, iters=args.iters, envs=5)
        cells.append(Cell(figure8.TASK, f"g{gamma:g}-novf", s, {**novf, "baseline": "time"}))
    run_grid(cells, args.out, workers=1)
    groups = collect(cells, args.out)
    print(f"| setting (γ = {gamma:g}) | return after {args.iters} iterations, mean ± s.e. | n |")
    print("|---|---|---|")
    for name in ("g0.99-l0", "g0.99-l0.96", "g0.99-l1", "g0.99-novf"):
        m, se, n = mean_se(value_at(groups.get((figure8.TASK, name), []), args.iters))
        print(f"| {name} | {m:.0f} ± {se:.0f} | {n} |")


if __name__ == "__main__":
    main()
