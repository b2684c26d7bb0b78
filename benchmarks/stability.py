"""Stability after the peak (issue #24): for each InvertedPendulum-v5 / InvertedDoublePendulum-v5
run of benchmarks/queue_pendulum.sh, the first iteration whose training return reaches the
task's maximum, the lowest return after it and how many later iterations fell below 95% of it.

    python benchmarks/stability.py                  # the tags of queue_pendulum.sh
    python benchmarks/stability.py --tags t6s d0s   # any others (e.g. the #24 screens)
    python benchmarks/stability.py --tags sb3 pr    # SB3-contrib (trpo_returns.py --lib sb3)

The maximum: 1000 on InvertedPendulum-v5 (reward 1 a step, 1,000-step limit); 9,300 on
InvertedDoublePendulum-v5 (reward ≈ 9.35 a step when balanced: 10 minus distance and velocity
penalties).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

OUT = Path(__file__).parent / "out"
CAP = {"InvertedPendulum-v5": 1000.0, "InvertedDoublePendulum-v5": 9300.0}


def one(d: Path, cap: float) -> str:
    done = (d / "final.json").is_file()
    curve = d / "curve.csv" if done else d / "run" / "progress.csv"  # a run still going
    if not curve.is_file():  # an SB3 run writes its curve at the end only
        return "(running)"
    with curve.open() as f:
        r = [float(x["return_mean"] or "nan") for x in csv.DictReader(f)]
    first = next((i for i, v in enumerate(r) if v >= cap), None)
    ev = json.loads((d / "final.json").read_text())["eval_deterministic"] if done else math.nan
    if not done:
        return (
            f"(running: {len(r)} iterations) " + _after(r, first, cap) if first is not None else ""
        )
    return (
        _after(r, first, cap) + f", eval {ev:.0f}"
        if first is not None
        else (f"never reached (best {max(v for v in r if not math.isnan(v)):.0f}), eval {ev:.0f}")
    )


def _after(r: list[float], first: int, cap: float) -> str:
    after = r[first:]
    low = sum(v < 0.95 * cap for v in after)
    return (
        f"reached at iteration {first}, lowest after {min(after):.0f}, "
        f"{low}/{len(after)} iterations below 95%, last {r[-1]:.0f}"
    )


TAGS = ("base5k", "fix5k", "rs5k", "pr5k", "base", "fix", "rs", "pr", "sb3")


def main() -> None:
    import argparse

    ap = argparse.ArgumentParser(description="stability after the peak (issue #24)")
    ap.add_argument("--tags", nargs="+", default=list(TAGS), help="run tags without optexp-")
    want = {t if t == "sb3" else f"optexp-{t}" for t in ap.parse_args().tags}
    print("| task | setting | seed | after the peak |")
    print("|---|---|---|---|")
    for task, cap in CAP.items():
        runs = [d for g in ("optexp-*-s*", "sb3-s*") for d in (OUT / task).glob(g) if d.is_dir()]
        tags = sorted({d.name.rsplit("-s", 1)[0] for d in runs} & want)
        for tag in tags:
            of_tag = [x for x in runs if x.name.rsplit("-s", 1)[0] == tag]
            for d in sorted(of_tag, key=lambda x: int(x.name.rsplit("-s", 1)[1])):
                print(f"| {task} | {tag} | {d.name.rsplit('-s', 1)[1]} | {one(d, cap)} |")


if __name__ == "__main__":
    main()
