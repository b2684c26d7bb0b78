"""Issue 21's comparisons from the committed grids: every number of BENCHMARKS.md's "faithful
set-ups" section, recomputed from the per-run ``progress.csv`` files (nothing is trained).

    python benchmarks/faithful_figures.py
"""

from __future__ import annotations

import math
from pathlib import Path

from optexp.experiments import figure4, figure8, figure9
from optexp.experiments.grid import collect, mean_se, value_at

OUT = Path("benchmarks/out")


def fmt(v: tuple[float, float, int]) -> str:
    m, se, n = v
    return (
        "—"
        if n == 0
        else f"{m:.0f} ± {se:.0f} ({n})"
        if abs(m) >= 100
        else f"{m:.1f} ± {se:.1f} ({n})"
    )


def diff(a: tuple[float, float, int], b: tuple[float, float, int]) -> str:
    """a − b in units of the difference's standard error."""
    if a[2] < 2 or b[2] < 2:
        return "—"
    return f"{(a[0] - b[0]) / math.hypot(a[1], b[1]):+.1f}"


def figure4_rows() -> None:
    settings = ("trpo", "trpo-gae", "trpo-time", "trpo-vf", "vine", "npg", "empirical", "max-kl",
                "cem", "cma")  # fmt: skip
    tasks = ("cartpole", "swimmer", "hopper", "walker")
    grid = figure4.cells(tasks=tasks, settings=settings)
    groups = collect(grid, OUT / "figure4-ch3")
    print("Figure 4 (return over the last 10% of the steps; steps used; median KL per step)")
    for t in tasks:
        best = figure4.best_npg(groups, t)
        ref = None
        for s in figure4.expand_settings(settings, t):
            runs = groups.get((t, s))
            if not runs or (s.startswith("npg-") and s != best):
                continue
            figs = [figure4.run_figures(r) for r in runs]
            v = mean_se([f["budget_return"] for f in figs])
            kls = [f["median_kl"] for f in figs if math.isfinite(f["median_kl"])]
            kl = f"{sum(kls) / len(kls):.3g}" if kls else "—"
            steps = sum(f["env_steps"] for f in figs) / len(figs)
            ref = v if s == "trpo" else ref
            vs = diff(v, ref) if ref is not None and s != "trpo" else ""
            print(f"| {t} | {s} | {fmt(v)} | {steps:,.0f} | {kl} | {vs} |")


def figure8_rows() -> None:
    mc = collect(figure8.cells(gammas=(0.99,)), OUT / "figure8-mc")
    td = collect(figure8.cells(gammas=(0.99,), lams=(0.0, 0.5, 1.0), vf_target="td_lambda",
                               no_vf=False), OUT / "figure8-td")  # fmt: skip
    print("Figure 8, γ 0.99, return after 20 iterations: λ | MC | TD(λ) | MC − TD in s.e.")
    for lam in figure8.LAMBDAS:
        key = ("cartpole", figure8.setting(0.99, lam))
        a = mean_se(value_at(mc[key], 20)) if key in mc else (math.nan, math.nan, 0)
        b = mean_se(value_at(td[key], 20)) if key in td else (math.nan, math.nan, 0)
        print(f"| {lam:g} | {fmt(a)} | {fmt(b)} | {diff(a, b)} |")
    nv = mean_se(value_at(mc[("cartpole", figure8.NO_VF)], 20))
    best = max(
        figure8.LAMBDAS,
        key=lambda lm: mean_se(value_at(mc[("cartpole", figure8.setting(0.99, lm))], 20))[0],
    )
    b = mean_se(value_at(mc[("cartpole", figure8.setting(0.99, best))], 20))
    z = mean_se(value_at(mc[("cartpole", figure8.setting(0.99, 0.0))], 20))
    print(
        f"No VF {fmt(nv)}; best λ {best:g} {fmt(b)}; λ 0 − best {diff(z, b)} s.e.; "
        f"No VF − best {diff(nv, b)} s.e."
    )


def figure9_rows() -> None:
    groups = collect(figure9.cells(figure="figure9", tasks=("biped",), seeds=5), OUT / "figure9-mc")
    for s in ("lam-0", "lam-0.96"):
        runs = groups.get(("biped", s), [])
        v = mean_se([r["final_return"] for r in runs])
        print(f"Figure 9 biped {s} (Eq. 32 targets): {fmt(v)}")


if __name__ == "__main__":
    figure4_rows()
    figure8_rows()
    figure9_rows()
