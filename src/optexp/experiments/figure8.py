"""Figure 8 of the thesis (sec. 4.6.3): GAE(γ, λ) on the cart-pole.

Left: learning curves of TRPO with GAE (Eq. 26) for λ ∈ {0, 0.5, 0.8, 0.9, 0.92, 0.96, 0.98, 0.99,
1} at γ = 0.99. Right: the performance after 20 iterations of policy optimization as γ and λ are
varied, a heat map (lighter is higher return; the thesis plots cost, so its white is the same).

One grid serves both: a cell per (γ, λ, seed), each running ``iters + 1`` iterations so that its
last progress row is the batch of the policy after ``iters`` updates (row 0 is the initial
policy). The curves are the γ = 0.99 row of the grid; the heat map reads row ``iters``.

Setup (sec. 4.6.2): linear policy, one 20-unit tanh hidden layer for V fitted by the trust
region of Eq. (33-34) on Eq. (32)'s Monte Carlo targets (the discounted return; the default,
``vf_target = monte_carlo``; TD(λ) targets, ``td_lambda``, are a labelled variant: the
thesis's footnote says they made no difference, but at λ = 0 they fit V by TD(0)), TRPO with
δ = 0.01. Batches are ``num_envs`` × 1000
steps: ``--scale thesis`` uses 20 × 1000 (the thesis's "20 trajectories of at most 1000 steps"
once the pole balances for the whole 1000 steps; our sampler collects a fixed number of steps,
so early batches hold more, shorter, episodes than the thesis's) and 21 seeds; ``small``, the
default, 5 × 1000 steps and 5 seeds (5.5 s per run on this shared machine: the 72-cell grid × 5
seeds took 36 minutes on one worker, BENCHMARKS.md).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from optexp.experiments.grid import (
    Cell,
    collect,
    mean_se,
    plot_heatmap,
    plot_panels,
    run_grid,
    value_at,
)

TASK = "cartpole"
LAMBDAS = (0.0, 0.5, 0.8, 0.9, 0.92, 0.96, 0.98, 0.99, 1.0)  # Fig. 8, left
CURVE_GAMMA = 0.99
GAMMAS = (0.9, 0.95, 0.96, 0.97, 0.98, 0.99, 0.995, 1.0)  # the heat map's rows
SCALES: dict[str, dict[str, int]] = {
    "small": {"envs": 5, "seeds": 5},
    "thesis": {"envs": 20, "seeds": 21},
}
DEFAULT_ITERS = 20  # "performance after 20 iterations of policy optimization"


NO_VF = "no-vf"  # sec. 4.6.3's "No VF" at γ = 0.99: the time-dependent baseline, no V


def setting(gamma: float, lam: float) -> str:
    return f"g{gamma:g}-l{lam:g}"


VF_TARGETS = ("monte_carlo", "td_lambda")
TARGET_LABEL = {"monte_carlo": "Monte Carlo V targets (Eq. 32)", "td_lambda": "TD(λ) V targets"}
SHORT_LABEL = {"monte_carlo": "MC V targets", "td_lambda": "TD(λ) V targets"}


def _check_target(vf_target: str) -> None:
    if vf_target not in VF_TARGETS:
        raise ValueError(f"unknown vf_target {vf_target!r}: use {', '.join(VF_TARGETS)}")


def cell_config(
    gamma: float,
    lam: float,
    *,
    iters: int,
    envs: int,
    steps: int | None = None,
    vf_target: str = "monte_carlo",
) -> dict[str, Any]:
    """The ``TrainConfig`` keys of one (γ, λ) run: the cart-pole's thesis setup."""
    return {
        "env": "ContinuousCartPole-v0",
        "algo": "trpo",
        "iters": iters + 1,  # row `iters` is the policy after `iters` updates
        "steps_per_iter": envs * 1000 if steps is None else steps,
        "num_envs": envs,
        "gamma": gamma,
        "lam": lam,
        "max_kl": 0.01,
        "policy_hidden": (),
        "vf_hidden": (20,),
        "vf_fit": "trust_region",
        "vf_target": vf_target,
        "torch_threads": 1,
    }


def no_vf_config(*, iters: int, envs: int, steps: int | None = None) -> dict[str, Any]:
    """The "No VF" curve (sec. 4.6.3): returns minus the time-dependent baseline, no value
    function, at the curves' γ."""
    cfg = cell_config(CURVE_GAMMA, 1.0, iters=iters, envs=envs, steps=steps)
    cfg.pop("vf_target")
    return {**cfg, "baseline": "time"}


def cells(
    *,
    scale: str = "small",
    seeds: int | None = None,
    iters: int = DEFAULT_ITERS,
    gammas: tuple[float, ...] = GAMMAS,
    lams: tuple[float, ...] = LAMBDAS,
    envs: int | None = None,
    steps: int | None = None,
    vf_target: str = "monte_carlo",
    no_vf: bool = True,
) -> list[Cell]:
    """Every run of the figure: the γ × λ grid (γ = 0.99 always included, for the curves) and,
    with ``no_vf``, the "No VF" curve."""
    if scale not in SCALES:
        raise ValueError(f"unknown scale {scale!r}: use {', '.join(SCALES)}")
    for name, grid in (("gamma", gammas), ("lambda", lams)):
        bad = [v for v in grid if not 0.0 <= v <= 1.0]
        if bad or not grid:
            raise ValueError(f"{name} values must lie in [0, 1], got {list(grid)}")
    if iters < 1:
        raise ValueError(f"iters must be >= 1, got {iters}")
    _check_target(vf_target)
    sc = SCALES[scale]
    n_seeds = sc["seeds"] if seeds is None else seeds
    n_envs = sc["envs"] if envs is None else envs
    if steps is not None and steps % n_envs:
        raise ValueError(f"steps {steps} per batch cannot be split over {n_envs} environments")
    gs = tuple(sorted({*gammas, CURVE_GAMMA}))
    # seed-major: a grid stopped part-way has whole heat maps for the seeds it finished
    out = [
        Cell(
            TASK,
            setting(g, lm),
            s,
            cell_config(g, lm, iters=iters, envs=n_envs, steps=steps, vf_target=vf_target),
        )
        for s in range(n_seeds)
        for g in gs
        for lm in lams
    ]
    if no_vf:
        cfg = no_vf_config(iters=iters, envs=n_envs, steps=steps)
        out += [Cell(TASK, NO_VF, s, cfg) for s in range(n_seeds)]
    return out


def reproduce(
    *,
    out: str | Path = "figures/figure8-small",
    scale: str = "small",
    seeds: int | None = None,
    iters: int = DEFAULT_ITERS,
    gammas: tuple[float, ...] = GAMMAS,
    lams: tuple[float, ...] = LAMBDAS,
    envs: int | None = None,
    steps: int | None = None,
    vf_target: str = "monte_carlo",
    workers: int = 1,
    retry_failed: bool = False,
    backend: str = "local",
    ray_address: str = "",
    log: Any = print,
) -> dict[str, Path]:
    """Run (or continue) the grid, then write ``figure8-curves.png``, ``figure8-heatmap.png``,
    ``summary.md`` and ``summary.json`` to ``out``. Returns the written paths."""
    out = Path(out)
    grid = cells(
        scale=scale, seeds=seeds, iters=iters, gammas=gammas, lams=lams, envs=envs, steps=steps,
        vf_target=vf_target,
    )  # fmt: skip
    log(f"figure8 ({scale}, {TARGET_LABEL[vf_target]}): {len(grid)} runs in {out}")
    n_done = [0]

    def done(r: dict[str, Any]) -> None:
        n_done[0] += 1
        msg = r.get("error") or f"final return {r['final_return']:.1f}"
        log(f"  [{n_done[0]}] {r['setting']}/s{r['seed']}: {msg}")

    run_grid(
        grid,
        out,
        workers=workers,
        retry_failed=retry_failed,
        on_done=done,
        backend=backend,
        ray_address=ray_address,
    )
    return summarize(grid, out, iters=iters, lams=lams)


def heat_values(
    groups: dict[tuple[str, str], list[dict[str, Any]]],
    gammas: tuple[float, ...],
    lams: tuple[float, ...],
    index: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean, standard error and seed count of the return at progress row ``index``, ``[G, L]``."""
    m = np.full((len(gammas), len(lams)), math.nan)
    se, n = m.copy(), np.zeros_like(m, dtype=int)
    for i, g in enumerate(gammas):
        for j, lm in enumerate(lams):
            runs = groups.get((TASK, setting(g, lm)))
            if runs:
                m[i, j], se[i, j], n[i, j] = mean_se(value_at(runs, index))
    return m, se, n


def summarize(grid: list[Cell], out: Path, *, iters: int, lams: tuple[float, ...]):
    groups = collect(grid, out)
    gammas = tuple(sorted({float(c.config["gamma"]) for c in grid if c.setting != NO_VF}))
    label = TARGET_LABEL[str(grid[0].config["vf_target"])]
    short = SHORT_LABEL[str(grid[0].config["vf_target"])]
    m, se, n = heat_values(groups, gammas, lams, iters)
    lines = [
        f"Mean episode return after {iters} iterations (mean ± s.e. over seeds; n seeds); {label}.",
        "",
        "| γ \\ λ | " + " | ".join(f"{lm:g}" for lm in lams) + " |",
        "|---|" + "---|" * len(lams),
    ]
    for i, g in enumerate(gammas):
        row = [
            "—" if not n[i, j]
            else f"{m[i, j]:.0f} (1)" if n[i, j] == 1
            else f"{m[i, j]:.0f} ± {se[i, j]:.0f} ({n[i, j]})"
            for j in range(len(lams))
        ]  # fmt: skip
        lines.append(f"| {g:g} | " + " | ".join(row) + " |")
    if np.isfinite(m).any():
        bi, bj = (int(k) for k in np.unravel_index(np.nanargmax(m), m.shape))
        lines += ["", f"Best cell: γ = {gammas[bi]:g}, λ = {lams[bj]:g} ({m[bi, bj]:.0f})."]
        if CURVE_GAMMA in gammas:
            r = gammas.index(CURVE_GAMMA)
            if np.isfinite(m[r]).any():
                jj = int(np.nanargmax(m[r]))
                lines.append(f"Best λ at γ = {CURVE_GAMMA:g}: {lams[jj]:g} ({m[r, jj]:.0f}).")
    nv = groups.get((TASK, NO_VF))
    if nv:
        a, b, k = mean_se(value_at(nv, iters))
        lines.append(
            f"No VF (sec. 4.6.3's time-dependent baseline, no V) at γ = {CURVE_GAMMA:g}: "
            f"{a:.0f} ± {b:.0f} ({k})."
        )
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    (out / "summary.json").write_text(
        json.dumps(
            {
                "iters": iters,
                "gammas": list(gammas),
                "lams": list(lams),
                "mean": [[None if math.isnan(x) else x for x in row] for row in m.tolist()],
                "se": [[None if math.isnan(x) else x for x in row] for row in se.tolist()],
                "seeds": n.tolist(),
                "no_vf": value_at(nv, iters) if nv else [],
            },
            indent=2,
        )
    )
    paths = {"table": out / "summary.md", "json": out / "summary.json"}
    curve_groups = {
        ("λ sweep", f"λ={lm:g}"): groups[(TASK, setting(CURVE_GAMMA, lm))]
        for lm in lams
        if (TASK, setting(CURVE_GAMMA, lm)) in groups
    }
    if nv:
        curve_groups[("λ sweep", "No VF")] = nv
    if curve_groups:
        paths["curves"] = plot_panels(
            curve_groups,
            ["λ sweep"],
            [*(f"λ={lm:g}" for lm in lams), "No VF"],
            out / "figure8-curves.png",
            title=f"Figure 8 left (optexp): γ = {CURVE_GAMMA:g}, {short}",
        )
    if np.isfinite(m).any():
        paths["heatmap"] = plot_heatmap(
            m,
            gammas,
            lams,
            out / "figure8-heatmap.png",
            row_label="γ",
            col_label="λ",
            title=f"Figure 8 right (optexp): return after {iters} iterations, {short}",
        )
    return paths
