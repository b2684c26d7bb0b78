"""Table 1 of the thesis (sec. 3.8.2): TRPO single path and vine on seven Atari games from pixels.

Each run uses the Atari family's preset (``config/defaults.toml``: the Mnih preprocessing,
the factored actions of sec. 3.13, the CNN of sec. 3.8.2, δ = 0.01, γ = 0.99). Scales:

``thesis``  Table 3: 500 iterations of 100K agent steps (single path) or ≈ 400K (vine: trunks of
            8 × 2,000 steps, 3,800 Q-values from K = 4 rollouts of 100 steps); about 30 hours a
            game on 16 cores in the thesis.
``small``   sized so that all 14 runs fit in about 10 hours on this 2-core machine: single path
            15 iterations of 10K steps (150K agent steps), vine 10 iterations of ≈ 14K steps
            (trunks 8 × 500, 400 Q-values, H = 25). Orders of magnitude below the thesis's
            50M and 200M steps: the rows measure the pipeline, not the thesis's scores.

``--steps N`` sets each run's agent-step budget instead (iterations = ⌈N / batch⌉). "Steps"
are agent steps (4 frames each) throughout. The summary puts our rows under the thesis's rows
and OpenAI baselines' ``trpo_mpi`` at 10M agent steps, in Table 1's column order, and reports
the steps per second of sampling and of the update.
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
    log_finished_cells,
    mean_se,
    plot_panels,
    run_grid,
)

GAMES = ("beam_rider", "breakout", "enduro", "pong", "qbert", "seaquest", "space_invaders")
ENV_IDS = {
    "beam_rider": "ALE/BeamRider-v5",
    "breakout": "ALE/Breakout-v5",
    "enduro": "ALE/Enduro-v5",
    "pong": "ALE/Pong-v5",
    "qbert": "ALE/Qbert-v5",
    "seaquest": "ALE/Seaquest-v5",
    "space_invaders": "ALE/SpaceInvaders-v5",
}
HEADERS = ("B. Rider", "Breakout", "Enduro", "Pong", "Q*bert", "Seaquest", "S. Invaders")
SAMPLINGS = ("single-path", "vine")
# Table 1 of the thesis, in its column order
THESIS_ROWS: dict[str, tuple[float, ...]] = {
    "Random": (354, 1.2, 0, -20.4, 157, 110, 179),
    "Human [Mni+13]": (7456, 31.0, 368, -3.0, 18900, 28010, 3690),
    "Deep Q Learning [Mni+13]": (4092, 168.0, 470, 20.0, 1952, 1705, 581),
    "UCC-I [Guo+14]": (5702, 380, 741, 21, 20025, 2995, 692),
    "TRPO - single path (thesis)": (1425.2, 10.8, 534.6, 20.9, 1973.5, 1908.6, 568.4),
    "TRPO - vine (thesis)": (859.5, 34.2, 430.8, 20.9, 7732.5, 788.4, 450.2),
}
# OpenAI baselines' published Atari benchmark: trpo_mpi at 10M agent steps (40M frames), 6 runs
BASELINES_TRPO_MPI = (683, 15.0, 24.8, 2.8, 2486, 710, 458)

SCALES: dict[str, dict[str, dict[str, Any]]] = {
    "small": {
        "single-path": {"iters": 15, "steps_per_iter": 10_000},
        "vine": {"iters": 10, "vine_trunk_len": 500, "vine_q_values": 400, "vine_rollout_len": 25},
    },
    "thesis": {  # Table 3 (the vine settings are the Atari preset's)
        "single-path": {"iters": 500, "steps_per_iter": 100_000},
        "vine": {"iters": 500},
    },
}


def run_config(game: str, sampling: str, scale: str, steps: int | None = None) -> dict[str, Any]:
    """The ``TrainConfig`` keys of one run (the rest comes from the Atari preset)."""
    if game not in ENV_IDS:
        raise ValueError(f"unknown Table 1 game {game!r}: use {', '.join(GAMES)}")
    if sampling not in SAMPLINGS:
        raise ValueError(f"unknown sampling {sampling!r}: use single-path, vine or both")
    if scale not in SCALES:
        raise ValueError(f"unknown scale {scale!r}: use small or thesis")
    cfg: dict[str, Any] = {
        "env": ENV_IDS[game],
        "algo": "trpo",
        "sampling": "single_path" if sampling == "single-path" else "vine",
        "num_envs": 8,
        "torch_threads": 1,
        **SCALES[scale][sampling],
    }
    if steps is not None:
        per_iter = cfg.get("steps_per_iter", 100_000) if sampling == "single-path" else None
        if per_iter is None:
            per_iter = _vine_steps_per_iter(cfg)
        cfg["iters"] = max(1, math.ceil(steps / per_iter))
    return cfg


def _vine_steps_per_iter(cfg: dict[str, Any]) -> int:
    """The vine's agent steps per iteration at most: trunk + Q-values × H."""
    from optexp.config import preset_for

    preset = preset_for(cfg["env"])
    get = lambda k: cfg.get(k, preset[k])
    return int(
        cfg["num_envs"] * get("vine_trunk_len") + get("vine_q_values") * get("vine_rollout_len")
    )


def cells(
    *,
    scale: str = "small",
    seeds: int = 1,
    games: tuple[str, ...] = GAMES,
    samplings: tuple[str, ...] = SAMPLINGS,
    steps: int | None = None,
) -> list[Cell]:
    """Every run of the table (the thesis ran each game once: one seed by default)."""
    return [
        Cell(g, s, seed, run_config(g, s, scale, steps))
        for g in games
        for s in samplings
        for seed in range(seeds)
    ]


def reproduce(
    *,
    out: str | Path = "figures/table1-small",
    scale: str = "small",
    seeds: int = 1,
    games: tuple[str, ...] = GAMES,
    samplings: tuple[str, ...] = SAMPLINGS,
    steps: int | None = None,
    workers: int = 1,
    retry_failed: bool = False,
    backend: str = "local",
    ray_address: str = "",
    log: Any = print,
) -> dict[str, Path]:
    """Run (or continue) the grid, then write ``summary.md``, ``summary.json`` and
    ``table1.png`` (learning curves against agent steps) to ``out``. ``backend="ray"`` runs
    the cells as Ray tasks (the games spread over a cluster; ``out`` on a shared file system)."""
    out = Path(out)
    grid = cells(scale=scale, seeds=seeds, games=games, samplings=samplings, steps=steps)
    log(f"table1 ({scale}): {len(grid)} runs in {out}")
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
    return summarize(grid, out, games, samplings)


def _speeds(runs: list[dict[str, Any]]) -> tuple[float, float]:
    """Agent steps per second of sampling and of the update (policy step + value fit)."""
    steps = sum(r["rows"][-1]["env_steps"] for r in runs if r["rows"])
    t_s = sum(row["time_sampling"] for r in runs for row in r["rows"])
    t_u = sum(row["time_policy"] + row["time_value"] for r in runs for row in r["rows"])
    return (steps / t_s if t_s else math.nan, steps / t_u if t_u else math.nan)


def table_markdown(
    groups: dict[tuple[str, str], list[dict[str, Any]]],
    games: tuple[str, ...],
    samplings: tuple[str, ...],
) -> str:
    """Table 1's layout: the thesis's rows, baselines' trpo_mpi, then ours (mean ± s.e. over
    seeds of the final return, agent steps per run)."""
    cols = [HEADERS[GAMES.index(g)] for g in games]
    lines = ["| | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]

    def fmt(v: float) -> str:
        return f"{v:g}"

    for name, vals in THESIS_ROWS.items():
        lines.append(f"| {name} | " + " | ".join(fmt(vals[GAMES.index(g)]) for g in games) + " |")
    lines.append(
        "| baselines trpo_mpi, 10M agent steps | "
        + " | ".join(fmt(BASELINES_TRPO_MPI[GAMES.index(g)]) for g in games)
        + " |"
    )
    speed_lines = []
    for s in samplings:
        cells_txt = []
        for g in games:
            runs = groups.get((g, s))
            if not runs:
                cells_txt.append("—")
                continue
            m, se, n = mean_se([r["final_return"] for r in runs])
            st = int(np.mean([r["env_steps"] for r in runs]))
            err = f" ± {se:.1f}" if n > 1 else ""
            cells_txt.append(f"{m:.1f}{err} ({n} seed{'s' if n > 1 else ''}, {st:,} steps)")
            sp, up = _speeds(runs)
            speed_lines.append(f"- {g} {s}: sampling {sp:.0f} steps/s, update {up:.0f} steps/s")
        lines.append(f"| optexp TRPO - {s} | " + " | ".join(cells_txt) + " |")
    text = "\n".join(lines)
    text += (
        "\n\nOur rows: the mean episode score (unclipped) over the last 10% of iterations; "
        "agent steps per run in brackets (the thesis: 50M single path, 200M vine; trpo_mpi: "
        "10M).\n"
    )
    if speed_lines:
        text += "\nAgent steps per second (time_sampling; time_policy + time_value):\n"
        text += "\n".join(speed_lines) + "\n"
    return text


def summarize(
    grid: list[Cell], out: Path, games: tuple[str, ...], samplings: tuple[str, ...]
) -> dict[str, Path]:
    groups = collect(grid, out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.md").write_text(table_markdown(groups, games, samplings))
    (out / "summary.json").write_text(
        json.dumps(
            {f"{g}/{s}": [r["final_return"] for r in runs] for (g, s), runs in groups.items()},
            indent=2,
        )
    )
    paths = {"table": out / "summary.md", "json": out / "summary.json"}
    if groups:
        paths["plot"] = plot_panels(
            groups, games, list(samplings), out / "table1.png", title="Table 1 (optexp)",
            x="env_steps",
        )  # fmt: skip
    return paths
