"""Mean-action evaluation at step milestones of one long optexp run (resumable).

    python benchmarks/milestones.py --env Ant-v5 --seed 0 --milestones 1e6 2e6 3e6 \
        [--tag=-long] [--set key=value ...]

Trains with the task's preset (plus ``--set`` overrides) into
``benchmarks/out/<env>/optexp<tag>-s<seed>/run``, stopping at each milestone to evaluate the
newest checkpoint (10 episodes, sampled and mean action: ``trpo_returns.run_optexp`` at each
milestone). Results go to ``milestones.json`` beside the run (``final.json`` and ``curve.csv``
hold the latest milestone's); a stopped run resumes from its checkpoint and milestones
already evaluated are skipped.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from trpo_returns import OUT, run_optexp


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--env", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--milestones", type=float, nargs="+", required=True, metavar="STEPS")
    ap.add_argument("--tag", default="-long")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()

    from optexp.config import make_config

    extra = dict(kv.split("=", 1) for kv in args.set)
    steps_per_iter = make_config({"env": args.env, "seed": args.seed, **extra}).steps_per_iter
    out = OUT / args.env / f"optexp{args.tag}-s{args.seed}"
    out.mkdir(parents=True, exist_ok=True)
    record = out / "milestones.json"
    done = json.loads(record.read_text()) if record.is_file() else []
    for m in sorted(args.milestones):
        iters = -(-int(m) // steps_per_iter)
        if any(d["iters"] == iters for d in done):
            continue
        # trains (or resumes) to this milestone, evaluates, writes final.json and curve.csv
        run_optexp(args.env, int(m), args.seed, out, extra)
        done.append({"iters": iters, **json.loads((out / "final.json").read_text())})
        record.write_text(json.dumps(done, indent=2))
        print(json.dumps(done[-1]))


if __name__ == "__main__":
    main()
