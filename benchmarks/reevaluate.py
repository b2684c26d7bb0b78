"""Evaluate finished optexp cells of benchmarks/out again with 100 episodes per mode.

    python benchmarks/reevaluate.py --task InvertedDoublePendulum-v5 --tags optexp-t2 optexp-d0

Writes ``eval100.json`` beside each cell's ``final.json`` (as ``trpo_returns.py`` now does for
new runs, on the same reset seeds: 5,000,000 + 1,000 · the run's seed on), skipping cells that
have one (``--again``: replacing it).
The 10-episode evaluations of ``final.json`` can hide a policy's falls: a mean action that fell
from 23% of InvertedDoublePendulum-v5's reset states scored 9355 on 10 episodes, 7243 on 100.
SB3 cells are evaluated by ``trpo_returns.py`` only (their model is kept from now on).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from table_1m import OUT
from trpo_returns import EVAL_EPISODES, wide_seed, write_eval100


def summary(out: Path, task: str, tags: list[str]) -> None:
    """One row per tag: every seed's 100-episode mean-action return (falls in brackets)."""
    print(f"| {task} | seeds: mean action over 100 episodes (falls) |")
    print("|---|---|")
    for tag in tags:
        cells = []
        for d in sorted((out / task).glob(f"{tag}-s*"), key=lambda p: p.name):
            head, seed = d.name.rsplit("-s", 1)
            f = d / "eval100.json"
            if head == tag and f.is_file():
                det = json.loads(f.read_text())["deterministic"]
                falls = det.get("falls")
                more = "" if falls is None else f" ({falls:.0f})"
                cells.append((int(seed), f"{seed}: {det['return_mean']:.0f}{more}"))
        print(f"| {tag} | {', '.join(c for _, c in sorted(cells)) or 'none'} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--task", required=True)
    ap.add_argument("--tags", nargs="+", required=True, metavar="TAG")
    ap.add_argument("--out", type=Path, default=OUT, help="the cells' folder (another worktree's)")
    ap.add_argument("--again", action="store_true", help="replace existing eval100.json files")
    ap.add_argument(
        "--summary", action="store_true", help="only print the cells' eval100.json as a table"
    )
    args = ap.parse_args()
    if args.summary:
        summary(args.out, args.task, args.tags)
        return
    from optexp.run.evaluate import evaluate

    for tag in args.tags:
        for d in sorted((args.out / args.task).glob(f"{tag}-s*")):
            head, seed = d.name.rsplit("-s", 1)
            if (
                head != tag
                or not (d / "final.json").is_file()
                or ((d / "eval100.json").exists() and not args.again)
            ):
                continue
            if not (d / "run").is_dir():
                print(d.name, "has no run folder here (another worktree's cell?): skipped")
                continue
            ev = evaluate(d / "run", episodes=EVAL_EPISODES, seed=wide_seed(int(seed)))
            write_eval100(d, ev)
            print(d.name, json.dumps({m: round(v["return_mean"]) for m, v in ev.items()}),
                  "falls", {m: int(v["falls"]) for m, v in ev.items()})  # fmt: skip


if __name__ == "__main__":
    main()
