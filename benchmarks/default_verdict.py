"""Issue #24's goals for one shared-default candidate, task by task, from benchmarks/out.

    python benchmarks/default_verdict.py --tag optexp-t8
    python benchmarks/default_verdict.py --tag optexp-t8 --seeds 0 1 2 3 4
    python benchmarks/default_verdict.py --tag optexp-t8 --episodes 100

For each development task: the candidate's mean-action evaluation at 1M steps (every seed,
mean ± standard error), and against it

- SB3-contrib's TRPO with its defaults, run by the same script (``sb3`` run folders): "ahead"
  needs the difference to exceed two standard errors of the difference (√(se₁² + se₂²)),
  "behind" likewise the other way, otherwise "level"; the goal asks for "ahead" where SB3 is not
  at the task's maximum;
- the best published TRPO figure (ANCHORS.md; mean ± std over its seeds, so its standard error
  is std/√n): the goal is "level or ahead";
- the task's tuned preset where it has one (the issue: the four tuned tasks lose nothing, level
  within two standard errors, or the preset stays).

Nothing here decides by itself: fewer than 5 seeds are flagged, and seeds used for tuning must
not be passed (the screens ran on seeds 100-101; the evidence cells use 0-4).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics

from table_1m import OUT, _finals

DEV = (
    "Hopper-v5", "Walker2d-v5", "Swimmer-v5", "Ant-v5", "Reacher-v5", "Pusher-v5",
    "InvertedDoublePendulum-v5",
)  # fmt: skip
# ANCHORS.md, "Published TRPO returns at 1M steps": the best figure per task (mean, std, seeds)
PUBLISHED = {
    "Hopper-v5": (3372.0, 215.0, 3, "SB3-contrib"),
    "Walker2d-v5": (4502.0, 234.0, 3, "SB3-contrib"),
    "Swimmer-v5": (359.0, 2.0, 3, "SB3-contrib, γ 0.9999"),
    "Ant-v5": (3554.0, 591.0, 3, "SB3-contrib"),
}
# the tuned presets' 1M evidence (table_1m.py's rows "preset as shipped")
PRESET = {
    "Hopper-v5": ["optexp-sb3like", "optexp-p4"],
    "Walker2d-v5": ["optexp-p3", "optexp-p4"],
    "Ant-v5": ["optexp-a21"],
    "Swimmer-v5": ["optexp-p1fix", "optexp-p4"],
}
# a task's maximum where it has one (InvertedDoublePendulum-v5: 10 per step less a small
# distance penalty, ≈ 9,360 over 1,000 steps); an SB3 mean within 1% of it is "at the maximum"
MAXIMUM = {"InvertedDoublePendulum-v5": 9360.0}


def mean_se(v: list[float]) -> tuple[float, float]:
    """Mean and standard error (sample std / √n; nan for one value)."""
    if len(v) < 2:
        return (v[0] if v else math.nan), math.nan
    return statistics.mean(v), statistics.stdev(v) / math.sqrt(len(v))


def compare(a: tuple[float, float], b: tuple[float, float]) -> str:
    """ "ahead", "behind" or "level" for a against b at two standard errors of the difference."""
    se = math.hypot(a[1], b[1])
    if not math.isfinite(se) or se == 0.0:
        return "n/a"
    z = (a[0] - b[0]) / se
    word = "ahead" if z > 2 else "behind" if z < -2 else "level"
    return f"{word} ({z:+.1f} se)"


def _evals(
    task: str, tags: list[str], seeds: set[int] | None, wide: bool
) -> list[tuple[int, float]]:
    """(seed, mean-action return) per finished cell: final.json's 10 episodes, or with
    ``wide`` eval100.json's 100 (cells without one left out)."""
    out = []
    for s, f in _finals(task, tags, seeds):
        if wide:
            files = [OUT / task / f"{t}-s{s}" / "eval100.json" for t in tags]
            found = [json.loads(p.read_text()) for p in files if p.is_file()]
            if not found:
                continue  # no 100-episode evaluation for this cell (yet)
            out.append((s, float(found[0]["deterministic"]["return_mean"])))
        else:
            out.append((s, f["eval_deterministic"]))
    return out


def _fmt(m: tuple[float, float]) -> str:
    digits = 1 if (math.isfinite(m[1]) and m[1] < 5) or abs(m[0]) < 100 else 0
    se = f" ± {m[1]:.{digits}f}" if math.isfinite(m[1]) else ""
    return f"{m[0]:.{digits}f}{se}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--tag", required=True, help="the candidate's run tag, e.g. optexp-t8")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    ap.add_argument(
        "--episodes",
        type=int,
        choices=(10, 100),
        default=10,
        help="the mean-action evaluation: final.json's 10 episodes or eval100.json's 100 "
        "(reevaluate.py; cells without one are left out)",
    )
    ap.add_argument("--tasks", nargs="+", default=list(DEV), help="default: the development set")
    ap.add_argument(
        "--versus",
        default=None,
        help="another candidate's tag for one more column (e.g. optexp-d0, the old default)",
    )
    args = ap.parse_args()
    wide = args.episodes == 100
    seeds = set(args.seeds)
    print(
        f"| task | {args.tag}: every seed | mean ± s.e. | SB3-contrib defaults (same script) "
        "| vs SB3 | best published | vs published | tuned preset | vs preset |"
        + (f" {args.versus} | vs it |" if args.versus else "")
    )
    print("|---|---|---|---|---|---|---|---|---|" + ("---|---|" if args.versus else ""))
    for task in args.tasks:
        ours = _evals(task, [args.tag], seeds, wide)
        if not ours:
            print(f"| {task} | not run | | | | | | | |")
            continue
        m = mean_se([v for _, v in ours])
        each = ", ".join(f"{s}: {v:.0f}" for s, v in ours)
        if len(ours) < 5:
            each += f" (**{len(ours)} seeds**)"
        sb3 = _evals(task, ["sb3"], seeds, wide)
        if sb3:
            ms = mean_se([v for _, v in sb3])
            at_max = task in MAXIMUM and ms[0] >= 0.99 * MAXIMUM[task]
            sb3_cell = f"{_fmt(ms)} ({len(sb3)})" + (" at the maximum" if at_max else "")
            vs_sb3 = compare(m, ms)
        else:
            sb3_cell, vs_sb3 = "not run", ""
        if task in PUBLISHED:
            mu, sd, n, who = PUBLISHED[task]
            pub = (mu, sd / math.sqrt(n))
            pub_cell, vs_pub = f"{mu:.0f} ± {sd:.0f} sd, {n} ({who})", compare(m, pub)
        else:
            pub_cell, vs_pub = "none", ""
        if task in PRESET:
            pre = _evals(task, PRESET[task], None, wide)
            mp = mean_se([v for _, v in pre])
            pre_cell, vs_pre = f"{_fmt(mp)} ({len(pre)})", compare(m, mp)
        else:
            pre_cell, vs_pre = "none", ""
        versus = ""
        if args.versus:
            other = _evals(task, [args.versus], seeds, wide)
            if other:
                mo = mean_se([v for _, v in other])
                versus = f" {_fmt(mo)} ({len(other)}) | {compare(m, mo)} |"
            else:
                versus = " not run | |"
        print(
            f"| {task} | {each} | {_fmt(m)} | {sb3_cell} | {vs_sb3} | {pub_cell} | {vs_pub} "
            f"| {pre_cell} | {vs_pre} |" + versus
        )


if __name__ == "__main__":
    main()
