"""Figure 4 of the thesis (sec. 3.8.1): the chapter-3 optimizers on the locomotion tasks.

Tasks: the cart-pole (linear policy), and the swimmer, hopper and walker with the thesis's
rewards (``ThesisSwimmer-v0`` …, :mod:`optexp.envs.locomotion`). Settings (the curves):

==============  =====================================================================
``trpo``        single-path TRPO (sec. 3.5.1): Q̂ the discounted return along the trajectory
``vine``        vine TRPO (sec. 3.5.2)
``npg-<s>``     natural gradient with fixed step size s, swept in factors of about three
``empirical``   TRPO with the empirical FIM (sec. 3.6)
``max-kl``      TRPO with the max-KL constraint of Eq. (13) (cart-pole only, as the thesis)
``cem``         cross-entropy method, Algorithm 1 with [SL06]'s extra noise
``cma``         CMA-ES
``trpo-gae``    extra, labelled: chapter 4's TRPO, GAE(γ, λ) from a fitted V (standardized Â)
``trpo-time``   extra (``--algos``): Q̂ minus sec. 4.6.3's time-dependent baseline
``trpo-vf``     extra (``--algos``): Q̂ minus a fitted V (Algorithm 2; V fitted to Q̂, Eq. 32)
==============  =====================================================================

Chapter 3's set-up (the default rows): every single-path method (trpo, npg, empirical, max-kl)
uses ``advantage = returns`` with no baseline and no advantage standardization, i.e. Eq. (16)
with the raw Monte Carlo Q̂, and the natural gradient's fixed step is on that raw objective (so
its sweep is on another scale than a standardized one). Segments the batch's end cuts are left
out of the update (they have no complete return).

Equal budgets: every method but the vine (whose simulator steps Table 2 sets through H and the
Q-values) gets the same environment steps per task, ``iters × steps``. The single-path methods
take ``steps`` per iteration; CEM and CMA, whose iterations take a varying number of steps
(one episode per candidate), run until their steps reach the budget (``max_env_steps``), and
CEM's extra noise falls to zero over the first half of the budget (``cem_extra_decay_steps``),
so it ends within the run. The plot is against environment steps; the summary gives each
setting's steps used, its median KL per step and its return over the last 10% of the budget.

``--scale thesis`` uses Table 2's batch sizes and 200 iterations (a many-core job);
``--scale small`` shrinks batches and iterations so that the cart-pole panel takes minutes and
the whole grid a few hours on a 2-core machine; ``--scale medium`` runs 4× small's budget
(100 iterations of 5000 steps), about 6 h for the locomotion tasks' main rows on this
machine's two workers. All keep δ = 0.01, γ = 0.99, Table 2's network sizes and vine
parameters (H, K) and five seeds. The plot shows, per task, mean ± standard error over seeds
(the natural gradient at its best step size per task, as the thesis "took the best value
according to the final performance"); the table lists every setting.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from optexp.experiments.grid import Cell, collect, log_finished_cells, plot_panels, run_grid

TASKS = ("cartpole", "swimmer", "hopper", "walker")
SETTINGS = ("trpo", "vine", "npg", "empirical", "max-kl", "cem", "cma", "trpo-gae")
EXTRA_SETTINGS = ("trpo-time", "trpo-vf")
# factors of about three (sec. 3.8.1), on the raw objective: Q̂ is not standardized
NPG_STEPS = (0.001, 0.003, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0)
ENV_IDS = {
    "cartpole": "ContinuousCartPole-v0",
    "swimmer": "ThesisSwimmer-v0",
    "hopper": "ThesisHopper-v0",
    "walker": "ThesisWalker2d-v0",
}
# Table 2: hidden layer size, simulation steps per iteration (single path), vine H and Q-values
TABLE2 = {
    "cartpole": {"hidden": (), "sp_steps": 20_000, "H": 50, "q": 500},
    "swimmer": {"hidden": (30,), "sp_steps": 50_000, "H": 50, "q": 500},
    "hopper": {"hidden": (50,), "sp_steps": 1_000_000, "H": 100, "q": 2500},
    "walker": {"hidden": (50,), "sp_steps": 1_000_000, "H": 100, "q": 2500},
}
SCALES: dict[str, dict[str, dict[str, Any]]] = {
    # per task: iterations, single-path batch, vine trunk (envs × steps) and Q-values, population
    "small": {
        "cartpole": {"iters": 25, "steps": 5_000, "envs": 5, "trunk": 400, "q": 200, "pop": 20},
        "swimmer": {"iters": 25, "steps": 5_000, "envs": 5, "trunk": 400, "q": 100, "pop": 10},
        "hopper": {"iters": 25, "steps": 5_000, "envs": 5, "trunk": 400, "q": 100, "pop": 10},
        "walker": {"iters": 25, "steps": 5_000, "envs": 5, "trunk": 400, "q": 100, "pop": 10},
    },
    "medium": {
        "cartpole": {"iters": 100, "steps": 5_000, "envs": 5, "trunk": 400, "q": 200, "pop": 20},
        "swimmer": {"iters": 100, "steps": 5_000, "envs": 5, "trunk": 400, "q": 100, "pop": 20},
        "hopper": {"iters": 100, "steps": 5_000, "envs": 5, "trunk": 400, "q": 100, "pop": 20},
        "walker": {"iters": 100, "steps": 5_000, "envs": 5, "trunk": 400, "q": 100, "pop": 20},
    },
    "thesis": {
        t: {
            "iters": 200,
            "steps": TABLE2[t]["sp_steps"],
            "envs": 50,
            "trunk": 1000,
            "q": TABLE2[t]["q"],
            "pop": 100,
        }
        for t in TASKS
    },
}


def budget(task: str, scale: str) -> int:
    """The environment steps every method but the vine gets on ``task``: iters × steps."""
    sc = SCALES[scale][task]
    return int(sc["iters"] * sc["steps"])


def setting_config(task: str, setting: str, scale: str) -> dict[str, Any]:
    """The ``TrainConfig`` keys of one curve of Figure 4 at ``scale``."""
    sc = SCALES[scale][task]
    t2 = TABLE2[task]
    base: dict[str, Any] = {
        "env": ENV_IDS[task],
        "iters": sc["iters"],
        "steps_per_iter": sc["steps"],
        "num_envs": sc["envs"],
        "gamma": 0.99,
        "max_kl": 0.01,
        "policy_hidden": t2["hidden"],
        "torch_threads": 1,
    }
    if task != "cartpole":
        base.update(normalize_obs=True, vf_hidden=(64, 64), lam=0.97, fvp_subsample=0.1)
    if task == "walker":  # recorded in each run's config.json: the reward's impact clip
        base["env_kwargs"] = {"impact_clip": 1.0}
    # chapter 3 (sec. 3.5.1): Q̂ the discounted return along the trajectory, no baseline, the
    # raw objective of Eq. (16) (no standardization: npg's fixed step is on this scale)
    ch3 = {"advantage": "returns", "baseline": "none", "normalize_advantages": False}
    algo, _, arg = setting.partition("-")
    if setting == "trpo":
        return {**base, **ch3, "algo": "trpo"}
    if setting == "trpo-gae":  # chapter 4's estimator (Eq. 26), standardized Â
        return {**base, "algo": "trpo"}
    if setting == "trpo-time":  # Q̂ − b(k_t), sec. 4.6.3's time-dependent baseline
        return {**base, **ch3, "algo": "trpo", "baseline": "time"}
    if setting == "trpo-vf":  # Q̂ − V(s_t), V fitted to Q̂ (Algorithm 2, Eq. 32)
        return {
            **base, **ch3, "algo": "trpo", "baseline": "value_function",
            "vf_target": "monte_carlo",
        }  # fmt: skip
    if setting == "vine":
        return {
            **base,
            "algo": "trpo",
            "sampling": "vine",
            "num_envs": 16 if scale == "thesis" else sc["envs"],
            "vine_trunk_len": sc["trunk"],
            "vine_rollout_len": t2["H"],
            "vine_actions_per_state": 4,
            "vine_q_values": sc["q"],
        }
    if algo == "npg":
        return {**base, **ch3, "algo": "npg", "npg_step_size": float(arg)}
    if setting == "empirical":
        return {**base, **ch3, "algo": "trpo", "fisher": "empirical"}
    if setting == "max-kl":
        return {**base, **ch3, "algo": "trpo", "kl": "max"}
    if setting in ("cem", "cma"):
        b = budget(task, scale)
        out = {
            **base,
            "algo": setting,
            "population": sc["pop"],
            "dfo_init_std": 0.5 if task != "cartpole" else 1.0,
            # a cap that cannot bind: an iteration takes >= 1 step per candidate
            "iters": -(-b // sc["pop"]),
            "max_env_steps": b,  # the same environment steps as the single-path methods
            "checkpoint_every": 10,
        }
        if setting == "cem":
            out["cem_extra_decay_steps"] = b // 2  # [SL06]'s noise ends within the budget
        return out
    known = ", ".join((*SETTINGS, *EXTRA_SETTINGS))
    raise ValueError(f"unknown Figure 4 setting {setting!r}: use {known}")


def expand_settings(settings: tuple[str, ...], task: str) -> list[str]:
    """The curves of one panel: ``npg`` becomes its step-size sweep; ``max-kl`` is cart-pole only
    (sec. 3.8.1: "only tractable on the cart-pole problem")."""
    out: list[str] = []
    for s in settings:
        if s == "npg":
            out += [f"npg-{v:g}" for v in NPG_STEPS]
        elif s == "max-kl" and task != "cartpole":
            continue
        else:
            out.append(s)
    return out


def cells(
    *, scale: str = "small", seeds: int = 5, tasks: tuple[str, ...] = TASKS,
    settings: tuple[str, ...] = SETTINGS,
) -> list[Cell]:  # fmt: skip
    """Every run of the figure."""
    for t in tasks:
        if t not in TASKS:
            raise ValueError(f"unknown Figure 4 task {t!r}: use {', '.join(TASKS)}")
    if scale not in SCALES:
        raise ValueError(f"unknown scale {scale!r}: use {', '.join(SCALES)}")
    out = []
    for t in tasks:
        for s in expand_settings(settings, t):
            cfg = setting_config(t, s, scale)
            out += [Cell(t, s, seed, cfg) for seed in range(seeds)]
    if not out:  # e.g. --tasks hopper --algos max-kl
        raise ValueError(
            f"no Figure 4 runs for tasks {', '.join(tasks)} and settings {', '.join(settings)}: "
            "max-kl runs on the cart-pole only (sec. 3.8.1; the exact Eq. (13) step needs every "
            "state's P×P Fisher matrix)"
        )
    return out


def run_figures(run: dict[str, Any]) -> dict[str, float]:
    """One finished run's summary figures: ``env_steps`` used, ``median_kl`` (the median over
    iterations of the mean KL between successive policies; NaN for cem/cma, which take no
    trust-region step) and ``budget_return`` (the mean of the iterations' mean returns over the
    last 10% of the run's environment steps: the same window for every method on an equal
    budget, whatever its steps per iteration)."""
    import math

    import numpy as np

    rows = run["rows"]
    if not rows:
        return {"env_steps": 0.0, "median_kl": math.nan, "budget_return": math.nan}
    steps = float(rows[-1]["env_steps"])
    kl = np.array([r.get("kl", math.nan) for r in rows], dtype=float)
    med = float(np.nanmedian(kl)) if np.isfinite(kl).any() else math.nan
    tail = [
        r["return_mean"] for r in rows
        if r["env_steps"] > 0.9 * steps and math.isfinite(r["return_mean"])
    ]  # fmt: skip
    ret = float(np.mean(tail)) if tail else float(run["final_return"])
    return {"env_steps": steps, "median_kl": med, "budget_return": ret}


def best_npg(groups: dict, task: str) -> str | None:
    """The natural-gradient step size with the best mean return over the last 10% of the
    budget on ``task``."""
    import numpy as np

    best, best_v = None, -np.inf
    for (t, s), runs in groups.items():
        if t == task and s.startswith("npg-"):
            v = float(np.nanmean([run_figures(r)["budget_return"] for r in runs]))
            if v > best_v:
                best, best_v = s, v
    return best


def budget_table(
    groups: dict[tuple[str, str], list[dict[str, Any]]],
    tasks: tuple[str, ...],
    settings: list[str],
    scale: str,
) -> str:
    """Markdown: per task and setting, seeds, environment steps used, median KL per step and
    the return over the last 10% of the steps (mean ± s.e., every seed)."""
    import math

    import numpy as np

    from optexp.experiments.grid import mean_se

    lines = []
    for t in tasks:
        lines.append(f"- {t}: budget {budget(t, scale):,} environment steps (vine: Table 2's H, K)")
    lines += [
        "",
        "| task | setting | seeds | env steps used | median KL per step | return, last 10% of "
        "steps, mean ± s.e. | every seed |",
        "|---|---|---|---|---|---|---|",
    ]
    for t in tasks:
        for s in settings:
            runs = sorted(groups.get((t, s), []), key=lambda r: r["seed"])
            if not runs:
                continue
            figs = [run_figures(r) for r in runs]
            m, se, n = mean_se([f["budget_return"] for f in figs])
            steps = float(np.mean([f["env_steps"] for f in figs]))
            kls = [f["median_kl"] for f in figs if math.isfinite(f["median_kl"])]
            kl = f"{float(np.mean(kls)):.3g}" if kls else "—"
            each = ", ".join(f"{f['budget_return']:.1f}" for f in figs)
            lines.append(f"| {t} | {s} | {n} | {steps:,.0f} | {kl} | {m:.1f} ± {se:.1f} | {each} |")
    return "\n".join(lines)


def reproduce(
    *,
    out: str | Path = "figures/figure4",
    scale: str = "small",
    seeds: int = 5,
    tasks: tuple[str, ...] = TASKS,
    settings: tuple[str, ...] = SETTINGS,
    workers: int = 2,
    retry_failed: bool = False,
    backend: str = "local",
    ray_address: str = "",
    log: Any = print,
) -> dict[str, Path]:
    """Run (or continue) the grid, then write ``figure4.png``, ``summary.md`` and
    ``summary.json`` to ``out``. Returns the written paths."""

    out = Path(out)
    grid = cells(scale=scale, seeds=seeds, tasks=tasks, settings=settings)
    log(f"figure4 ({scale}): {len(grid)} runs in {out}")
    done = log_finished_cells(log)

    run_grid(
        grid,
        out,
        workers=workers,
        retry_failed=retry_failed,
        on_done=done,
        backend=backend,
        ray_address=ray_address,
    )
    return summarize(grid, out, tasks, settings, scale)


def summarize(
    grid: list[Cell], out: Path, tasks: tuple[str, ...], settings: tuple[str, ...],
    scale: str = "small",
):  # fmt: skip
    import json

    groups = collect(grid, out)
    all_settings = []
    for t in tasks:
        for s in expand_settings(settings, t):
            if s not in all_settings:
                all_settings.append(s)
    table = (
        "Figure 4 (optexp): chapter 3's single-path estimator (Q̂ the discounted return, no "
        "baseline, raw objective) for trpo, npg, empirical and max-kl; trpo-gae is chapter 4's "
        "GAE with a fitted V. Every method but the vine on the same environment-step budget.\n\n"
    )
    table += budget_table(groups, tasks, all_settings, scale)
    notes = []
    for t in tasks:
        b = best_npg(groups, t)
        if b is not None:
            edge = b in (f"npg-{NPG_STEPS[0]:g}", f"npg-{NPG_STEPS[-1]:g}")
            notes.append(
                f"- {t}: best natural-gradient step {b[4:]}"
                + (
                    " — at the end of the swept range, so the sweep may not contain the best"
                    if edge
                    else ""
                )
            )
    if notes:
        table += (
            "\n\nNatural gradient (sec. 3.8.1: the best step of a sweep in factors of three):\n"
        )
        table += "\n".join(notes)
    (out / "summary.md").write_text(table + "\n")
    summary = {}
    for (t, s), runs in groups.items():
        runs = sorted(runs, key=lambda r: r["seed"])
        figs = [run_figures(r) for r in runs]
        summary[f"{t}/{s}"] = {
            "seeds": [r["seed"] for r in runs],
            "budget_return": [f["budget_return"] for f in figs],
            "env_steps": [f["env_steps"] for f in figs],
            "median_kl": [None if f["median_kl"] != f["median_kl"] else f["median_kl"]
                          for f in figs],
        }  # fmt: skip
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    # the plot: natural gradient at its best step size per task, against environment steps
    plot_groups = {}
    best = {t: best_npg(groups, t) for t in tasks}
    for (t, s), runs in groups.items():
        if s.startswith("npg-"):
            if s == best.get(t):
                plot_groups[(t, "npg (best step)")] = runs
        else:
            plot_groups[(t, s)] = runs
    curve_names = ["npg (best step)" if s == "npg" else s for s in settings]
    paths = {"table": out / "summary.md", "json": out / "summary.json"}
    if plot_groups:
        paths["plot"] = plot_panels(
            plot_groups, tasks, curve_names, out / "figure4.png",
            title="Figure 4 (optexp), equal step budgets",
            x="env_steps",
        )  # fmt: skip
    return paths
