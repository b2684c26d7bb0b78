"""npg and vpg on standardized advantages (the library default) or on the raw objective (the
thesis's fixed penalty, sec. 3.7; what `reproduce figure4` runs): the thesis cart-pole with its
defaults (linear policy, GAE from a 20-unit V), 20 iterations, seeds 10-14 (no tuning used them).

    python benchmarks/npg_objective.py            # resumable: finished runs are read, not rerun

Prints one row per (algorithm, objective, step size): the mean over seeds of the last three
iterations' training return ± its standard error, the median KL per step, every seed. Run folders
go to benchmarks/out/npg-objective/.
"""

from __future__ import annotations

import csv
import shutil
import statistics as st
from pathlib import Path

import optexp

OUT = Path(__file__).parent / "out" / "npg-objective"
SEEDS = (10, 11, 12, 13, 14)
ITERS = 20


def _run(algo: str, seed: int, standardize: bool, step: float | None) -> Path:
    name = f"{algo}-{'std' if standardize else 'raw'}{'' if step is None else f'-{step:g}'}"
    d = OUT / f"{name}-s{seed}"
    p = d / "progress.csv"
    if p.is_file() and sum(1 for _ in p.open()) == ITERS + 1:
        return d
    shutil.rmtree(d, ignore_errors=True)
    kw: dict = {"algo": algo, "iters": ITERS, "seed": seed, "normalize_advantages": standardize}
    if step is not None:
        kw["npg_step_size"] = step
    optexp.train(out=str(d), progress=False, torch_threads=1, **kw)
    return d


def main() -> None:
    cells = [("npg", n, s) for n in (True, False) for s in (0.3, 1.0, 3.0, 10.0)]
    cells += [("vpg", n, None) for n in (True, False)]
    print("| algorithm | advantages | step | return (last 3 iterations) | median KL | seeds |")
    print("|---|---|---|---|---|---|")
    for algo, norm, step in cells:
        ret, kls = [], []
        for seed in SEEDS:
            with (_run(algo, seed, norm, step) / "progress.csv").open() as f:
                rows = list(csv.DictReader(f))
            ret.append(st.mean(float(r["return_mean"]) for r in rows[-3:]))
            kls.append(st.median(float(r["kl"]) for r in rows if r["kl"]))
        se = st.stdev(ret) / len(ret) ** 0.5
        print(
            f"| {algo} | {'standardized' if norm else 'raw'} | {'' if step is None else step} "
            f"| {st.mean(ret):.0f} ± {se:.0f} | {st.median(kls):.4f} "
            f"| {', '.join(f'{x:.0f}' for x in ret)} |"
        )


if __name__ == "__main__":
    main()
