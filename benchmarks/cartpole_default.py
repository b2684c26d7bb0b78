"""Time for the embedded default (``optexp train``: TRPO + GAE, continuous cart-pole) to reach a
mean return of 950, over seeds.

    python benchmarks/cartpole_default.py --seeds 0 1 2 3 4
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import optexp


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--target", type=float, default=950.0)
    args = ap.parse_args()
    rows = []
    for seed in args.seeds:
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            res = optexp.train(seed=seed, out=f"{d}/run", progress=False)
            total = time.perf_counter() - t0
        hit = next((r for r in res.rows if r["return_mean"] >= args.target), None)
        rows.append(
            (
                seed,
                hit["iteration"] if hit else None,
                hit["env_steps"] if hit else None,
                hit["wall_time"] if hit else None,
                res.rows[-1]["return_mean"],
                total,
            )
        )
        print(
            f"seed {seed}: reached {args.target:g} at iteration {rows[-1][1]}, "
            f"{rows[-1][2]} steps, {rows[-1][3] and round(rows[-1][3], 1)} s; "
            f"final return {rows[-1][4]:.1f}; whole run {total:.1f} s"
        )
    hits = [r for r in rows if r[1] is not None]
    print(
        f"reached in {len(hits)}/{len(rows)} seeds; median time to {args.target:g}: "
        f"{statistics.median(r[3] for r in hits):.1f} s, median steps "
        f"{statistics.median(r[2] for r in hits):.0f}; median whole run "
        f"{statistics.median(r[5] for r in rows):.1f} s"
    )


if __name__ == "__main__":
    main()
