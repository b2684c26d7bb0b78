"""The screens of issue #24 (benchmarks/queue_defaults.sh): one table, a row per task, a column
per candidate, each cell the mean over the screen's seeds of the mean-action evaluation (and of
the training return over the last 10% of steps), every seed listed; a cell still running shows
its latest training return.

    python benchmarks/screens.py                       # tags d0s t1s t3s t2s t4s t5s, seeds 100 101
    python benchmarks/screens.py --tags d0s t1s --seeds 100 101

Screens only eliminate candidates (2 tuning seeds, 300k steps); evidence is the 1M-step table.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import statistics
from pathlib import Path

OUT = Path(__file__).parent / "out"
DEV = (
    "Hopper-v5", "Walker2d-v5", "Swimmer-v5", "Ant-v5", "Reacher-v5", "Pusher-v5",
    "InvertedDoublePendulum-v5",
)  # fmt: skip


def _cell(out: Path, task: str, tag: str, seeds: list[int]) -> tuple[str, float]:
    evals, trains, parts = [], [], []
    for s in seeds:
        d = out / task / f"optexp-{tag}-s{s}"
        f = d / "final.json"
        if f.is_file():
            r = json.loads(f.read_text())
            evals.append(r["eval_deterministic"])
            trains.append(r["train_return_last10pct"])
            parts.append(f"{r['eval_deterministic']:.0f}")
        elif (d / "run" / "progress.csv").is_file():
            with (d / "run" / "progress.csv").open() as fh:
                rows = list(csv.DictReader(fh))
            last = rows[-1] if rows else {}
            parts.append(f"(run {float(last.get('env_steps', 0)) / 1e3:.0f}k: "
                         f"{float(last.get('return_mean') or 'nan'):.0f})")  # fmt: skip
        else:
            parts.append("–")
    if not evals:
        return " ".join(parts), math.nan
    m = statistics.mean(evals)
    return f"**{m:.0f}** / {statistics.mean(trains):.0f} ({', '.join(parts)})", m


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--tags", nargs="+", default=["d0s", "t1s", "t3s", "t2s", "t4s", "t5s"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[100, 101])
    ap.add_argument("--tasks", nargs="+", default=list(DEV))
    ap.add_argument("--out", type=Path, default=OUT, help="the runs' folder (benchmarks/out)")
    a = ap.parse_args()
    print("cells: mean-action eval / training last 10% (every seed's eval)\n")
    print("| task | " + " | ".join(a.tags) + " | best |")
    print("|---|" + "---|" * (len(a.tags) + 1))
    for task in a.tasks:
        cells = [_cell(a.out, task, t, a.seeds) for t in a.tags]
        done = [(m, t) for (_, m), t in zip(cells, a.tags, strict=True) if not math.isnan(m)]
        best = max(done)[1] if len(done) == len(a.tags) else ""
        print(f"| {task} | " + " | ".join(c for c, _ in cells) + f" | {best} |")


if __name__ == "__main__":
    main()
