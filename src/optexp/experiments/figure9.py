"""Figures 9 and 10 of the thesis (sec. 4.6.3): GAE on the 3D robots.

Figure 9: biped locomotion (``ThesisHumanoid-v0``) and quadruped locomotion (``ThesisAnt-v0``);
Figure 10: the biped getting up (``ThesisHumanoidStandup-v0``). Every curve is TRPO (δ = 0.01)
at γ = 0.995, with policy and value both tanh 100-50-25 (sec. 4.6.2):

============  ==========================================================================
``lam-0``     GAE λ = 0 (the one-step TD residual: low variance, most bias)
``lam-0.96``  GAE λ = 0.96 (the thesis's best on the quadruped)
``lam-1``     GAE λ = 1 (returns minus V: no bias from V)
``no-vf``     "No VF": the time-dependent baseline of sec. 4.6.3, no value function fitted
============  ==========================================================================

``--scale thesis``: the thesis's batches (50,000 steps for the biped, 200,000 for the quadruped
and standing up), 1000 iterations (the thesis states 1000 for the biped; its quadruped and
standing plots are taken to span as many), 9 seeds for the biped and 5 for the others: a
many-core job (the thesis: 2 h per biped trial on 16 cores, 4 h per other trial on 32).
``--scale small``: 2 × 4000-step batches, 30 iterations (50 for standing up) and 3 seeds, sized
from measured iteration times (about 10 s per 8000-step iteration on this shared 2-core machine,
BENCHMARKS.md) so that each figure finishes in about two hours on one worker; it shows the start
of learning only.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from optexp.config import THESIS_3D_NETWORK
from optexp.experiments.grid import (
    Cell,
    collect,
    log_finished_cells,
    plot_panels,
    run_grid,
    summary_table,
)

FIGURE_TASKS: dict[str, tuple[str, ...]] = {
    "figure9": ("biped", "quadruped"),
    "figure10": ("standup",),
}
TASKS = ("biped", "quadruped", "standup")
SETTINGS = ("lam-0", "lam-0.96", "lam-1", "no-vf")
GAMMA = 0.995
ENV_IDS = {
    "biped": "ThesisHumanoid-v0",
    "quadruped": "ThesisAnt-v0",
    "standup": "ThesisHumanoidStandup-v0",
}
# per task: iterations, steps per batch, parallel environments, seeds. Each environment runs at
# least the 2000-step cap per batch, so that every environment ends an episode in every batch
# (No VF needs complete returns: it leaves out a segment the batch's end cuts).
SCALES: dict[str, dict[str, dict[str, int]]] = {
    "small": {
        "biped": {"iters": 30, "steps": 8000, "envs": 2, "seeds": 3},
        "quadruped": {"iters": 30, "steps": 8000, "envs": 2, "seeds": 3},
        "standup": {"iters": 50, "steps": 8000, "envs": 2, "seeds": 3},
    },
    "thesis": {
        "biped": {"iters": 1000, "steps": 50_000, "envs": 10, "seeds": 9},
        "quadruped": {"iters": 1000, "steps": 200_000, "envs": 20, "seeds": 5},
        "standup": {"iters": 1000, "steps": 200_000, "envs": 20, "seeds": 5},
    },
}


VF_TARGETS = ("monte_carlo", "td_lambda")


def setting_config(
    task: str, setting: str, scale: str, vf_target: str = "monte_carlo"
) -> dict[str, Any]:
    """The ``TrainConfig`` keys of one curve at ``scale``; V is fitted to ``vf_target``
    (Eq. 32's Monte Carlo returns by default; ``td_lambda`` is the labelled variant)."""
    if vf_target not in VF_TARGETS:
        raise ValueError(f"unknown vf_target {vf_target!r}: use {', '.join(VF_TARGETS)}")
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}: use {', '.join(TASKS)}")
    if scale not in SCALES:
        raise ValueError(f"unknown scale {scale!r}: use {', '.join(SCALES)}")
    sc = SCALES[scale][task]
    base: dict[str, Any] = {
        "env": ENV_IDS[task],
        "algo": "trpo",
        "iters": sc["iters"],
        "steps_per_iter": sc["steps"],
        "num_envs": sc["envs"],
        "gamma": GAMMA,
        "max_kl": 0.01,
        "policy_hidden": THESIS_3D_NETWORK,
        "vf_hidden": THESIS_3D_NETWORK,
        "vf_fit": "trust_region",
        "normalize_obs": True,
        "torch_threads": 1,
    }
    if task in ("biped", "quadruped"):  # recorded in each run's config.json (docs/tasks.md)
        base["env_kwargs"] = {"impact_clip": 1.0}
    if setting == "no-vf":
        return {**base, "baseline": "time", "lam": 1.0}
    kind, _, lam = setting.partition("-")
    if kind == "lam" and setting in SETTINGS:
        return {**base, "lam": float(lam), "vf_target": vf_target}
    raise ValueError(f"unknown setting {setting!r}: use {', '.join(SETTINGS)}")


def cells(
    *,
    figure: str = "figure9",
    scale: str = "small",
    seeds: int | None = None,
    tasks: tuple[str, ...] | None = None,
    settings: tuple[str, ...] = SETTINGS,
    iters: int | None = None,
    steps: int | None = None,
    vf_target: str = "monte_carlo",
) -> list[Cell]:
    """Every run of ``figure``; ``seeds``, ``iters`` and ``steps`` (per batch) override the
    scale's (``steps`` keeps the scale's environments where it divides evenly, else uses one)."""
    if figure not in FIGURE_TASKS:
        raise ValueError(f"unknown figure {figure!r}: use {', '.join(FIGURE_TASKS)}")
    allowed = FIGURE_TASKS[figure]
    tasks = allowed if tasks is None else tasks
    for t in tasks:
        if t not in allowed:
            raise ValueError(f"unknown {figure} task {t!r}: use {', '.join(allowed)}")
    out = []
    for t in tasks:
        for s in settings:
            cfg = setting_config(t, s, scale, vf_target)
            if iters is not None:
                cfg["iters"] = iters
            if steps is not None:
                cfg["steps_per_iter"] = steps
                if steps % cfg["num_envs"]:
                    cfg["num_envs"] = 1
            n = SCALES[scale][t]["seeds"] if seeds is None else seeds
            out += [Cell(t, s, seed, cfg) for seed in range(n)]
    return out


def reproduce(
    *,
    figure: str = "figure9",
    out: str | Path = "figures/figure9-small",
    scale: str = "small",
    seeds: int | None = None,
    tasks: tuple[str, ...] | None = None,
    settings: tuple[str, ...] = SETTINGS,
    iters: int | None = None,
    steps: int | None = None,
    vf_target: str = "monte_carlo",
    workers: int = 1,
    retry_failed: bool = False,
    backend: str = "local",
    ray_address: str = "",
    log: Any = print,
) -> dict[str, Path]:
    """Run (or continue) the grid, then write ``<figure>.png``, ``summary.md`` and
    ``summary.json`` to ``out``. Returns the written paths."""
    out = Path(out)
    grid = cells(
        figure=figure, scale=scale, seeds=seeds, tasks=tasks, settings=settings, iters=iters,
        steps=steps, vf_target=vf_target,
    )  # fmt: skip
    label = "Monte Carlo V targets (Eq. 32)" if vf_target == "monte_carlo" else "TD(λ) V targets"
    log(f"{figure} ({scale}, {label}): {len(grid)} runs in {out}")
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
    shown = tuple(dict.fromkeys(c.task for c in grid))
    groups = collect(grid, out)
    head = f"{figure}, γ = {GAMMA:g}, {label} (no-vf fits no V).\n\n"
    (out / "summary.md").write_text(head + summary_table(groups, shown, settings) + "\n")
    (out / "summary.json").write_text(
        json.dumps(
            {f"{t}/{s}": [r["final_return"] for r in runs] for (t, s), runs in groups.items()},
            indent=2,
        )
    )
    paths = {"table": out / "summary.md", "json": out / "summary.json"}
    if groups:
        paths["plot"] = plot_panels(
            groups, shown, settings, out / f"{figure}.png",
            title=f"{figure.capitalize()}: γ = {GAMMA:g}, "
            + ("MC V targets" if vf_target == "monte_carlo" else "TD(λ) V targets"),
        )  # fmt: skip
    return paths
