"""A resumable grid of training runs (tasks × settings × seeds) in parallel worker processes.

Every thesis figure is a grid: :class:`Cell` names one run (``<out>/<task>/<setting>/s<seed>``)
and its config overrides; :func:`run_grid` runs the cells that are not finished, ``workers`` at a
time, each in its own process (``spawn``: nothing is shared), resuming a cell that has a
checkpoint and restarting one that failed before its first. A cell is finished once its
``done.json`` exists, so a stopped grid continues where it stopped, and a finished one costs
nothing to rerun. :func:`collect` reads the finished cells back for plots and tables.

The figure drivers (:mod:`optexp.experiments.figure4`, and the chapter-4 and Atari figures)
only build the list of cells and summarize it.
"""

from __future__ import annotations

import contextlib
import json
import math
import multiprocessing as mp
import shutil
import time
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

DONE = "done.json"
FAILED = "failed.txt"


@dataclass(frozen=True)
class Cell:
    """One run of a grid.

    Attributes:
        task: the panel it belongs to (e.g. ``hopper``).
        setting: the curve it belongs to (e.g. ``trpo-vine``).
        seed: its seed.
        config: ``TrainConfig`` keys for :func:`optexp.train` (``env`` included).
    """

    task: str
    setting: str
    seed: int
    config: dict[str, Any] = field(default_factory=dict)

    def folder(self, out: Path) -> Path:
        return Path(out) / self.task / self.setting / f"s{self.seed}"


class StaleCellError(ValueError):
    """A cell's folder holds a run made with other settings than the cell asks for."""


def _jsonable(key: str, v: Any) -> Any:
    """``v`` as ``config.json`` stores field ``key``: aliases resolved, tuples as lists."""
    from optexp.config import constraint

    with contextlib.suppress(Exception):  # not a field or a bad value: the run reports it
        v = constraint(key).coerce(key, v)
    return json.loads(json.dumps(v, default=str))


def stale_keys(cell: Cell, out: Path) -> list[str]:
    """The config keys whose value in the cell's stored ``run/config.json`` differs from
    ``cell.config`` (``[]`` when it agrees or no run was started). ``iters`` may grow on a run
    that has not finished (it resumes to the new count)."""
    path = cell.folder(out) / "run" / "config.json"
    if not path.is_file():
        return []
    stored = json.loads(path.read_text())
    done = (cell.folder(out) / DONE).is_file()
    from optexp.config import owned_only

    bad = []
    for key, want in owned_only(cell.config).items():  # the keys its run reads
        if key == "iters" and not done:
            continue
        if key not in stored or _jsonable(key, want) != stored[key]:
            bad.append(key)
    return bad


def check_not_stale(cells: Sequence[Cell], out: Path) -> None:
    """Raise :class:`StaleCellError` naming the first cell whose stored run disagrees with it.

    A grid reuses finished cells; one finished under other settings (an edited figure driver,
    another ``--iters``, another scale into the same ``--out``) would otherwise enter the figure
    silently."""
    for c in cells:
        bad = stale_keys(c, out)
        if bad:
            stored = json.loads((c.folder(out) / "run" / "config.json").read_text())
            diff = ", ".join(
                f"{k} {stored.get(k, '<unset>')!r} → {_jsonable(k, c.config[k])!r}" for k in bad[:3]
            )
            raise StaleCellError(
                f"{c.folder(out)} was run with other settings ({diff}): use another --out, or "
                "delete that folder to rerun it"
            )


def cell_status(cell: Cell, out: Path) -> str:
    """``done``, ``partial`` (has a checkpoint), ``failed`` or ``new``."""
    d = cell.folder(out)
    if (d / DONE).is_file():
        return "done"
    if (d / FAILED).is_file():
        return "failed"
    if (d / "run" / "checkpoints").is_dir() and any((d / "run" / "checkpoints").iterdir()):
        return "partial"
    return "new"


def run_cell(cell: Cell, out: str) -> dict[str, Any]:
    """Train (or resume) one cell; write ``done.json`` with its final figures. Runs in a worker."""
    import optexp

    d = cell.folder(Path(out))
    run = d / "run"
    d.mkdir(parents=True, exist_ok=True)
    (d / FAILED).unlink(missing_ok=True)
    t0 = time.perf_counter()
    try:
        from optexp.config import owned_only

        cfg = owned_only({**cell.config, "seed": cell.seed, "progress": False})
        if cell_status(cell, Path(out)) == "partial":
            res = optexp.train(resume=run, iters=cfg.get("iters"), progress=False)
        else:
            if run.exists():
                shutil.rmtree(run)  # a start that never reached its first checkpoint
            res = optexp.train(out=str(run), **cfg)
        rows = res.rows
        rets = [r["return_mean"] for r in rows]
        summary = {
            "task": cell.task,
            "setting": cell.setting,
            "seed": cell.seed,
            "final_return": final_return(rets),
            "iterations": len(rows),
            "env_steps": rows[-1]["env_steps"] if rows else 0,
            "wall_time": time.perf_counter() - t0,
        }
        (d / DONE).write_text(json.dumps(summary, indent=2))
        return summary
    except Exception as e:  # one failed cell must not stop the grid
        (d / FAILED).write_text(f"{type(e).__name__}: {e}\n\n{traceback.format_exc()}")
        return {"task": cell.task, "setting": cell.setting, "seed": cell.seed, "error": str(e)}


def final_return(returns: Sequence[float], frac: float = 0.1) -> float:
    """Mean of the iterations' mean returns over the last ``frac`` of iterations (at least one
    iteration with episodes), the figure a summary table reports."""
    vals = [r for r in returns if not math.isnan(r)]
    if not vals:
        return math.nan
    k = max(1, round(frac * len(returns)))
    tail = [r for r in returns[-k:] if not math.isnan(r)] or vals[-1:]
    return float(np.mean(tail))


def run_grid(
    cells: Sequence[Cell],
    out: str | Path,
    *,
    workers: int = 1,
    retry_failed: bool = False,
    on_done: Callable[[dict[str, Any]], None] | None = None,
    backend: str = "local",
    ray_address: str = "",
) -> list[dict[str, Any]]:
    """Run every unfinished cell, ``workers`` processes at a time; return their summaries.

    Finished cells are skipped; cells with a checkpoint resume; failed cells are skipped unless
    ``retry_failed`` (their error is in ``failed.txt``). Raises :class:`StaleCellError` before
    running anything if a cell's folder holds a run made with other settings. With
    ``backend="ray"`` the cells are Ray tasks (:func:`run_grid_ray`) instead of local processes.
    """
    if backend not in ("local", "ray"):
        raise ValueError(f"grid backend {backend!r} unknown: use local or ray")
    out = Path(out)
    check_not_stale(cells, out)
    todo = []
    for c in cells:
        st = cell_status(c, out)
        if st == "done" or (st == "failed" and not retry_failed):
            continue
        if st == "failed":
            (c.folder(out) / FAILED).unlink()
        todo.append(c)
    results: list[dict[str, Any]] = []
    if not todo:
        return results
    if backend == "ray":
        return run_grid_ray(todo, out, workers=workers, address=ray_address, on_done=on_done)
    if workers <= 1:
        for c in todo:
            r = run_cell(c, str(out))
            results.append(r)
            if on_done:
                on_done(r)
        return results
    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        pending: set[Future] = {pool.submit(run_cell, c, str(out)) for c in todo}
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in finished:
                r = f.result()
                results.append(r)
                if on_done:
                    on_done(r)
    return results


def run_grid_ray(
    todo: Sequence[Cell],
    out: Path,
    *,
    workers: int,
    address: str = "",
    on_done: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """:func:`run_cell` for each cell as a Ray task (one CPU each), at most ``workers`` in
    flight, on the cluster at ``address`` (empty: a local Ray). ``out`` must be a folder every
    node sees (a shared file system). A task whose worker dies is retried by Ray, and
    :func:`run_cell` resumes the cell from its newest checkpoint, as a rerun of the grid does."""
    from optexp.ray_cluster import init_ray

    ray = init_ray(address)
    task = ray.remote(num_cpus=1, max_retries=3)(run_cell)
    queue = list(todo)
    pending: dict[Any, Cell] = {}
    results: list[dict[str, Any]] = []
    while queue or pending:
        while queue and len(pending) < max(1, workers):
            c = queue.pop(0)
            pending[task.remote(c, str(out.resolve()))] = c
        ready, _ = ray.wait(list(pending), num_returns=1)
        for ref in ready:
            c = pending.pop(ref)
            try:
                r = ray.get(ref)
            except ray.exceptions.RayError as e:  # retries spent: recorded like a failed cell
                msg = str(e).splitlines()[0] if str(e) else type(e).__name__
                (c.folder(out) / FAILED).write_text(f"{type(e).__name__}: {msg}\n")
                r = {"task": c.task, "setting": c.setting, "seed": c.seed, "error": msg}
            results.append(r)
            if on_done:
                on_done(r)
    return results


def collect(cells: Sequence[Cell], out: str | Path) -> dict[tuple[str, str], list[dict[str, Any]]]:
    """``{(task, setting): [per finished seed: done.json + its progress rows]}``."""
    from optexp.run.logger import read_progress

    out = Path(out)
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for c in cells:
        d = c.folder(out)
        if not (d / DONE).is_file():
            continue
        info = json.loads((d / DONE).read_text())
        info["rows"] = read_progress(d / "run" / "progress.csv")
        groups.setdefault((c.task, c.setting), []).append(info)
    return groups


def mean_se(values: Sequence[float]) -> tuple[float, float, int]:
    """Mean, standard error (sample std / √n; NaN for one value) and n of the finite values."""
    v = np.array([x for x in values if math.isfinite(x)], dtype=float)
    n = len(v)
    if n == 0:
        return math.nan, math.nan, 0
    se = float(v.std(ddof=1) / math.sqrt(n)) if n > 1 else math.nan
    return float(v.mean()), se, n


def summary_table(
    groups: dict[tuple[str, str], list[dict[str, Any]]],
    tasks: Sequence[str],
    settings: Sequence[str],
) -> str:
    """A markdown table: per task and setting, mean ± s.e. of the final return and every seed."""
    lines = [
        "| task | setting | seeds | final return, mean ± s.e. | every seed |",
        "|---|---|---|---|---|",
    ]
    for t in tasks:
        for s in settings:
            runs = groups.get((t, s))
            if not runs:
                continue
            runs = sorted(runs, key=lambda r: r["seed"])
            m, se, n = mean_se([r["final_return"] for r in runs])
            each = ", ".join(f"{r['final_return']:.1f}" for r in runs)
            lines.append(f"| {t} | {s} | {n} | {m:.1f} ± {se:.1f} | {each} |")
    return "\n".join(lines)


def curves(runs: list[dict[str, Any]], x: str = "iteration") -> tuple[np.ndarray, ...]:
    """Mean and standard error of ``return_mean`` over seeds at each common x: (x, m, se).

    An iteration in which no episode ended has ``return_mean`` NaN; each point averages the seeds
    that have a value there (k of them, se = sample std / √k; 0 for k = 1), and x values where no
    seed has one are dropped, so a curve joins the iterations with data (the vine swimmer ends
    an episode only every few iterations). Shapes: [n'] each, n' ≤ the shortest run.
    """
    n = min(len(r["rows"]) for r in runs)
    if n == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    xs = np.array([row[x] for row in runs[0]["rows"][:n]], dtype=float)
    Y = np.array([[row["return_mean"] for row in r["rows"][:n]] for r in runs], dtype=float)
    each_x = [np.array([row[x] for row in r["rows"]], dtype=float) for r in runs]
    if x != "iteration" and not all(
        len(e) == len(each_x[0]) and np.array_equal(e, each_x[0]) for e in each_x
    ):
        xs, Y = _on_common_x(runs, each_x)
    keep = np.isfinite(Y).any(0)
    Y = Y[:, keep]  # [seeds, n']
    ok = np.isfinite(Y)
    k = ok.sum(0)  # seeds with a value at each x
    m = np.where(ok, Y, 0.0).sum(0) / k
    var = np.where(ok, (Y - m) ** 2, 0.0).sum(0) / np.maximum(k - 1, 1)
    se = np.where(k > 1, np.sqrt(var / k), 0.0)
    return xs[keep], m, se


def _on_common_x(
    runs: list[dict[str, Any]], each_x: list[np.ndarray], points: int = 100
) -> tuple[np.ndarray, np.ndarray]:
    """Each run's ``return_mean`` linearly interpolated onto ``points`` x values spanning the
    range every run covers (runs whose iterations take different numbers of environment
    steps, as CEM's): (x ``[points]``, Y ``[runs, points]``, NaN where a run has no finite
    value on both sides)."""
    lo = max(float(e[0]) for e in each_x)
    hi = min(float(e[-1]) for e in each_x)
    grid = np.linspace(lo, hi, points) if hi > lo else np.array([hi])
    Y = np.full((len(runs), grid.size), np.nan)
    for i, (r, e) in enumerate(zip(runs, each_x, strict=True)):
        y = np.array([row["return_mean"] for row in r["rows"]], dtype=float)
        ok = np.isfinite(y)
        if ok.any():
            Y[i] = np.interp(grid, e[ok], y[ok], left=np.nan, right=np.nan)
    return grid, Y


def plot_panels(
    groups: dict[tuple[str, str], list[dict[str, Any]]],
    tasks: Sequence[str],
    settings: Sequence[str],
    path: str | Path,
    *,
    title: str = "",
    x: str = "iteration",
) -> Path:
    """One panel per task, one curve per setting: mean ± standard error over seeds (as Fig. 4)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [t for t in tasks if any((t, s) in groups for s in settings)]
    if not shown:
        raise ValueError("no finished cells to plot")
    fig, axes = plt.subplots(1, len(shown), figsize=(4.6 * len(shown), 3.6), dpi=100)
    axes = np.atleast_1d(axes)
    for ax, t in zip(axes, shown, strict=True):
        for i, s in enumerate(settings):
            runs = groups.get((t, s))
            if not runs:
                continue
            xs, m, se = curves(runs, x)
            ax.plot(xs, m, color=f"C{i % 10}", label=f"{s} ({len(runs)})", lw=1.4)
            ax.fill_between(xs, m - se, m + se, color=f"C{i % 10}", alpha=0.2, lw=0)
        ax.set_title(t)
        ax.set_xlabel(x.replace("_", " "))
        if x == "env_steps":  # 120k, not 120000: the tick labels must not run together
            from matplotlib.ticker import FuncFormatter

            ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v / 1000:g}k"))
        ax.set_ylabel("mean episode return")
        ax.grid(alpha=0.3)
    handles: dict[str, Any] = {}
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(lab.rsplit(" (", 1)[0], h)  # one entry per setting
    fig.legend(list(handles.values()), list(handles), fontsize=7, loc="center right", frameon=False)
    fig.subplots_adjust(right=0.85)
    if title:
        fig.suptitle(title)
    fig.tight_layout(rect=(0, 0, 0.86, 1))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def value_at(runs: list[dict[str, Any]], index: int, key: str = "return_mean") -> list[float]:
    """``key`` of progress row ``index`` of each run (NaN where a run has fewer rows)."""
    return [float(r["rows"][index][key]) if len(r["rows"]) > index else math.nan for r in runs]


def plot_heatmap(
    values: np.ndarray,
    rows: Sequence[float],
    cols: Sequence[float],
    path: str | Path,
    *,
    row_label: str,
    col_label: str,
    title: str = "",
    annotate: np.ndarray | None = None,
) -> Path:
    """A heat map of ``values [len(rows), len(cols)]`` (NaN cells blank; lighter is higher, as
    the thesis's Fig. 8), each cell annotated with its value (or ``annotate``'s text)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    values = np.asarray(values, dtype=float)
    if values.shape != (len(rows), len(cols)):
        raise ValueError(f"values has shape {values.shape}, expected ({len(rows)}, {len(cols)})")
    size = (max(5.0, 1.6 + 0.75 * len(cols)), max(3.0, 1.4 + 0.5 * len(rows)))
    fig, ax = plt.subplots(figsize=size, dpi=100)
    im = ax.imshow(values, origin="lower", aspect="auto", cmap="gray")
    ax.set_xticks(range(len(cols)), [f"{c:g}" for c in cols])
    ax.set_yticks(range(len(rows)), [f"{r:g}" for r in rows])
    ax.set_xlabel(col_label)
    ax.set_ylabel(row_label)
    finite = values[np.isfinite(values)]
    mid = float(np.mean([finite.min(), finite.max()])) if finite.size else 0.0
    for i in range(len(rows)):
        for j in range(len(cols)):
            v = values[i, j]
            text = str(annotate[i, j]) if annotate is not None else f"{v:.0f}"
            if math.isfinite(v):
                ax.text(j, i, text, ha="center", va="center", fontsize=6,
                        color="k" if v > mid else "w")  # fmt: skip
    fig.colorbar(im, ax=ax)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def log_finished_cells(log: Callable[[str], None]) -> Callable[[dict[str, Any]], None]:
    """An ``on_done`` callback for :func:`run_grid`: one numbered line per finished cell."""
    n_done = [0]

    def done(r: dict[str, Any]) -> None:
        n_done[0] += 1
        msg = r.get("error") or f"final return {r['final_return']:.1f}"
        log(f"  [{n_done[0]}] {r['task']}/{r['setting']}/s{r['seed']}: {msg}")

    return done
