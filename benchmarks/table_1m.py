"""The 1M-step table of BENCHMARKS.md from benchmarks/out (run folders of trpo_returns.py).

    python benchmarks/table_1m.py
    python benchmarks/table_1m.py --task Ant-v5 --tags optexp-a21 --seeds 10 11 12 13 14

With ``--task`` and ``--tags``, one row for those runs only (``--seeds``: only those seeds).

One row per (task, setting): the settings pool run tags, e.g. the shipped Hopper-v5 preset is
its seeds 0-4 (run as the ablation ``-sb3like`` before it became the preset) and 5-9 (``-p4``,
the preset as shipped); Walker2d-v5's shared preset is ``-p3`` on seeds 0-4 and ``-p4`` (rerun as
shipped) on 5-9; Ant-v5's preset (λ 0.8) is ``-a21``, run with ``--set lam=0.8`` before it
became the preset. Mean ± standard error (sample std / √n) over seeds.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
from pathlib import Path

OUT = Path(__file__).parent / "out"
GOAL = {"Hopper-v5": 3400, "Walker2d-v5": 4500, "Ant-v5": 3600, "Swimmer-v5": 360}
ROWS: list[tuple[str, str, list[str]]] = [
    ("Hopper-v5", "**optexp, preset as shipped**", ["optexp-sb3like", "optexp-p4"]),
    ("Hopper-v5", "optexp, shared preset (-p3, 8 envs, normalized)", ["optexp-p3"]),
    ("Hopper-v5", "optexp, preset + reward normalization (-nr)", ["optexp-nr"]),
    ("Hopper-v5", "optexp, preset + observation normalization (-no)", ["optexp-no"]),
    ("Hopper-v5", "optexp, shared preset without observation normalization (-sno)", ["optexp-sno"]),
    ("Hopper-v5", "optexp, shared preset without either normalization (-snn)", ["optexp-snn"]),
    ("Hopper-v5", "SB3-contrib defaults", ["sb3"]),
    ("Hopper-v5", "SB3-contrib, rl-zoo settings", ["sb3zoo"]),
    ("Walker2d-v5", "**optexp, preset as shipped** (-p3, -p4)", ["optexp-p3", "optexp-p4"]),
    ("Walker2d-v5", "SB3-contrib defaults", ["sb3"]),
    ("Walker2d-v5", "SB3-contrib, rl-zoo settings", ["sb3zoo"]),
    ("Ant-v5", "**optexp, preset as shipped** (-a21: λ 0.8, σ₀ = e⁻¹)", ["optexp-a21"]),
    ("Ant-v5", "optexp, the preset in session 2026-12-17 b (-a19: λ 0.9)", ["optexp-a19"]),
    ("Ant-v5", "optexp, the preset until 2026-12-17 b (-p3: λ 0.95)", ["optexp-p3"]),
    ("Ant-v5", "optexp, λ 0.95 and σ₀ = e⁻² (-a9)", ["optexp-a9"]),
    ("Ant-v5", "optexp, λ 0.95, σ₀ = e⁻² and δ = 0.02 (-a11)", ["optexp-a11"]),
    ("Ant-v5", "optexp, λ 0.85 (-a20)", ["optexp-a20"]),
    ("Ant-v5", "SB3-contrib defaults", ["sb3"]),
    ("Ant-v5", "SB3-contrib, rl-zoo settings", ["sb3zoo"]),
    ("Swimmer-v5", "**optexp, preset as shipped**", ["optexp-p1fix", "optexp-p4"]),
    ("Swimmer-v5", "optexp, CG 25 / 20 epochs of 128 (-p3)", ["optexp-p3"]),
    ("Swimmer-v5", "SB3-contrib defaults (γ 0.99)", ["sb3"]),
    ("Swimmer-v5", "SB3-contrib, rl-zoo settings (γ 0.9999)", ["sb3zoo"]),
]


def _finals(task: str, tags: list[str], seeds: set[int] | None = None) -> list[tuple[int, dict]]:
    out = []
    for tag in tags:
        for d in sorted((OUT / task).glob(f"{tag}-s*")):
            head, seed = d.name.rsplit("-s", 1)
            if head != tag or not (d / "final.json").is_file():
                continue  # another tag's runs, a run's log, or a run not finished yet
            if seeds is None or int(seed) in seeds:
                out.append((int(seed), json.loads((d / "final.json").read_text())))
    return sorted(out, key=lambda x: x[0])


def _ms(v: list[float]) -> str:
    if len(v) < 2:
        return f"{v[0]:.0f}"
    se = statistics.stdev(v) / math.sqrt(len(v))
    digits = 1 if se < 5 else 0
    return f"{statistics.mean(v):.{digits}f} ± {se:.{digits}f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--task", help="with --tags: one row for these runs only")
    ap.add_argument("--tags", nargs="+", metavar="TAG")
    ap.add_argument("--seeds", nargs="+", type=int, metavar="SEED")
    args = ap.parse_args()
    if (args.task is None) != (args.tags is None) or (args.seeds and not args.tags):
        ap.error("--task and --tags go together (and --seeds needs them)")
    rows = [(args.task, " ".join(args.tags), args.tags)] if args.tags else ROWS
    seeds = set(args.seeds) if args.seeds else None
    print(
        "| task (goal) | setting | seeds | training (last 10%) | eval, sampled | "
        "**eval, mean action** | mean action, every seed (seed: return) |"
    )
    print("|---|---|---|---|---|---|---|")
    for task, name, tags in rows:
        f = _finals(task, tags, seeds)
        goal = GOAL.get(task, "")
        if not f:
            print(f"| {task} ({goal}) | {name} | 0 | not run yet | | | |")
            continue
        col = {k: [x[k] for _, x in f] for k in f[0][1]}
        each = ", ".join(f"{s}: {x['eval_deterministic']:.0f}" for s, x in f)
        print(
            f"| {task} ({goal}) | {name} | {len(f)} | {_ms(col['train_return_last10pct'])}"
            f" | {_ms(col['eval_stochastic'])} | **{_ms(col['eval_deterministic'])}** | {each} |"
        )


if __name__ == "__main__":
    main()
