"""Figure 4 of the thesis (sec. 3.8.1): the chapter-3 optimizers on the locomotion tasks.

Tasks: the cart-pole (linear policy), and the swimmer, hopper and walker with the thesis's
rewards (``ThesisSwimmer-v0`` …, :mod:`optexp.envs.locomotion`). Settings (the curves):

============  =======================================================================
``trpo``      single-path TRPO (sec. 3.5.1)
``vine``      vine TRPO (sec. 3.5.2)
``npg-<s>``   natural gradient with fixed step size s, swept in factors of three
``empirical`` TRPO with the empirical FIM (sec. 3.6)
``max-kl``    TRPO with the max-KL constraint of Eq. (13) (cart-pole only, as the thesis)
``cem``       cross-entropy method, Algorithm 1 with [SL06]'s extra noise
``cma``       CMA-ES
============  =======================================================================

``--scale thesis`` uses Table 2's batch sizes and 200 iterations (a many-core job);
``--scale small`` shrinks batches and iterations so the whole grid finishes in about two hours
on a 2-core machine. Both keep δ = 0.01, γ = 0.99, Table 2's network sizes and vine parameters
(H, K) and five seeds. The plot shows, per task, mean ± standard error over seeds of each
iteration's mean episode return (the natural gradient's best step size per task, as the thesis
"took the best value according to the final performance"); the table lists every setting.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from optexp.experiments.grid import Cell, collect, plot_panels, run_grid, summary_table

TASKS = ("cartpole", "swimmer", "hopper", "walker")
SETTINGS = ("trpo", "vine", "npg", "empirical", "max-kl", "cem", "cma")
NPG_STEPS = (0.1, 0.3, 1.0, 3.0, 9.0, 27.0)  # factors of three (sec. 3.8.1)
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
    algo, _, arg = setting.partition("-")
    if setting == "trpo":
        return {**base, "algo": "trpo"}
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
        return {**base, "algo": "npg", "npg_step_size": float(arg)}
    if setting == "empirical":
        return {**base, "algo": "trpo", "fisher": "empirical"}
    if setting == "max-kl":
        return {**base, "algo": "trpo", "kl": "max"}
    if setting in ("cem", "cma"):
        return {
            **base,
            "algo": setting,
            "population": sc["pop"],
            "dfo_init_std": 0.5 if task != "cartpole" else 1.0,
        }
    raise ValueError(f"unknown Figure 4 setting {setting!r}: use {', '.join(SETTINGS)}")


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
        raise ValueError(f"unknown scale {scale!r}: use small or thesis")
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


def best_npg(groups: dict, task: str) -> str | None:
    """The natural-gradient step size with the best mean final return on ``task``."""
    import numpy as np

    best, best_v = None, -np.inf
    for (t, s), runs in groups.items():
        if t == task and s.startswith("npg-"):
            v = float(np.nanmean([r["final_return"] for r in runs]))
            if v > best_v:
                best, best_v = s, v
    return best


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
    n_done = [0]

    def done(r: dict[str, Any]) -> None:
        n_done[0] += 1
        msg = r.get("error") or f"final return {r['final_return']:.1f}"
        log(f"  [{n_done[0]}] {r['task']}/{r['setting']}/s{r['seed']}: {msg}")

    run_grid(
        grid,
        out,
        workers=workers,
        retry_failed=retry_failed,
        on_done=done,
        backend=backend,
        ray_address=ray_address,
    )
    return summarize(grid, out, tasks, settings)


def summarize(grid: list[Cell], out: Path, tasks: tuple[str, ...], settings: tuple[str, ...]):
    import json

    groups = collect(grid, out)
    all_settings = []
    for t in tasks:
        for s in expand_settings(settings, t):
            if s not in all_settings:
                all_settings.append(s)
    table = summary_table(groups, tasks, all_settings)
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
    (out / "summary.json").write_text(
        json.dumps(
            {f"{t}/{s}": [r["final_return"] for r in runs] for (t, s), runs in groups.items()},
            indent=2,
        )
    )
    # the plot: natural gradient at its best step size per task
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
            plot_groups, tasks, curve_names, out / "figure4.png", title="Figure 4 (optexp)"
        )
    return paths
