"""Mean-action evaluation at step milestones of one long optexp run (resumable).

    python benchmarks/milestones.py --env Ant-v5 --seed 0 --milestones 1e6 2e6 3e6 \
        [--tag=-long] [--set key=value ...]

Trains with the task's preset (plus ``--set`` overrides) into
``benchmarks/out/<env>/optexp<tag>-s<seed>/run``, stopping at each milestone to evaluate the
newest checkpoint (10 episodes, sampled and mean action, as ``trpo_returns.py``). Results go to
``milestones.json`` beside the run; a stopped run resumes from its checkpoint and milestones
already evaluated are skipped.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

OUT = Path(__file__).parent / "out"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--env", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--milestones", type=float, nargs="+", required=True, metavar="STEPS")
    ap.add_argument("--tag", default="-long")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()

    import optexp
    from optexp.config import make_config
    from optexp.run.evaluate import evaluate

    extra = dict(kv.split("=", 1) for kv in args.set)
    cfg = make_config({"env": args.env, "seed": args.seed, **extra})
    out = OUT / args.env / f"optexp{args.tag}-s{args.seed}"
    run_dir = out / "run"
    record = out / "milestones.json"
    done = json.loads(record.read_text()) if record.is_file() else []
    for m in sorted(args.milestones):
        iters = -(-int(m) // cfg.steps_per_iter)
        if any(d["iters"] == iters for d in done):
            continue
        if (run_dir / "config.json").exists():
            res = optexp.train(resume=run_dir, iters=iters, progress=False)
        else:
            res = optexp.train(
                env=args.env, seed=args.seed, iters=iters, out=str(run_dir), progress=False, **extra
            )
        rows = res.rows
        last = rows[-1]["env_steps"]
        tail = [r["return_mean"] for r in rows if r["env_steps"] >= 0.9 * last]
        tail = [r for r in tail if not math.isnan(r)]
        ev = evaluate(run_dir, episodes=10)
        done.append(
            {
                "iters": iters,
                "env_steps": last,
                "train_return_last10pct": sum(tail) / len(tail) if tail else math.nan,
                "eval_stochastic": ev["stochastic"]["return_mean"],
                "eval_deterministic": ev["deterministic"]["return_mean"],
                "wall_time": rows[-1]["wall_time"],
            }
        )
        record.write_text(json.dumps(done, indent=2))
        print(json.dumps(done[-1]))


if __name__ == "__main__":
    main()
