"""Learning-curve plots from run folders' progress.csv; seeds of one setting as mean ± s.e."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from optexp.config import ConfigError
from optexp.run.logger import read_progress

PLOT_SUFFIXES = (".png", ".pdf", ".svg", ".jpg", ".jpeg")


def mean_and_stderr(
    xs: Sequence[np.ndarray], ys: Sequence[np.ndarray]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and standard error of ``n ≥ 2`` curves on a common x grid.

    Curves with identical x values are combined point by point; otherwise each is linearly
    interpolated onto the union of their x values inside the range they all cover.

    Returns:
        ``(x [G], mean [G], stderr [G])`` with stderr = sample std (ddof 1) / sqrt(n).
    """
    if len(xs) < 2:
        raise ValueError("mean_and_stderr needs at least two curves")
    if all(len(x) == len(xs[0]) and np.array_equal(x, xs[0]) for x in xs):
        grid = np.asarray(xs[0], dtype=float)
        Y = np.stack([np.asarray(y, dtype=float) for y in ys])
    else:
        lo = max(float(np.min(x)) for x in xs)
        hi = min(float(np.max(x)) for x in xs)
        grid = np.unique(np.concatenate([np.asarray(x, dtype=float) for x in xs]))
        grid = grid[(grid >= lo) & (grid <= hi)]
        Y = np.stack([np.interp(grid, x, y) for x, y in zip(xs, ys, strict=True)])
    n = Y.shape[0]
    return grid, Y.mean(0), Y.std(0, ddof=1) / math.sqrt(n)


def check_plot_out(out: str | Path) -> Path:
    """Refuse an output path that cannot be written, before any work."""
    p = Path(out)
    if p.is_dir():
        raise ConfigError(f"plot --out {str(p)!r} is a folder: give a file name")
    if p.suffix.lower() not in PLOT_SUFFIXES:
        raise ConfigError(
            f"plot --out {str(p)!r}: unsupported format {p.suffix or '(none)'!r}; use one of "
            + ", ".join(PLOT_SUFFIXES)
        )
    parent = p.absolute().parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError(f"plot --out {str(p)!r} is not writable (no write permission: {parent})")
    if p.exists() and not os.access(p, os.W_OK):
        raise ConfigError(f"plot --out {str(p)!r} is not writable")
    return p


def _label(d: Path) -> str:
    cfg = d / "config.json"
    if cfg.is_file():
        try:
            c = json.loads(cfg.read_text())
            if isinstance(c, dict):
                return f"{c.get('env')} {c.get('algo')}"
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            pass
    return d.name


def plot_runs(
    run_dirs: Sequence[str | Path],
    out: str | Path,
    x: str = "env_steps",
    y: str = "return_mean",
    title: str | None = None,
) -> Path:
    """Plot ``y`` against ``x`` for run folders into one image; returns its path.

    Runs with the same label (env and algorithm in config.json) form one group: a group of
    several runs (seeds) is drawn as their mean with a ± one standard error band
    (:func:`mean_and_stderr`), a single run as its curve.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = check_plot_out(out)
    groups: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for d in map(Path, run_dirs):
        rows = read_progress(d / "progress.csv")
        if rows:
            for col in (x, y):
                if col not in rows[0]:
                    raise ConfigError(
                        f"column {col!r} is not in {str(d / 'progress.csv')!r}: use one of "
                        + ", ".join(rows[0])
                    )
        rows = [r for r in rows if not math.isnan(r[y]) and not math.isnan(r[x])]
        if rows:
            xy = (np.array([r[x] for r in rows]), np.array([r[y] for r in rows]))
            groups.setdefault(_label(d), []).append(xy)
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=100)
    for i, (label, curves) in enumerate(groups.items()):
        colour = f"C{i % 10}"
        if len(curves) == 1:
            ax.plot(*curves[0], color=colour, label=label)
            continue
        gx, mean, se = mean_and_stderr([c[0] for c in curves], [c[1] for c in curves])
        ax.plot(gx, mean, color=colour, label=f"{label} (mean ± s.e., {len(curves)} runs)")
        ax.fill_between(gx, mean - se, mean + se, color=colour, alpha=0.25, linewidth=0)
    ax.set_xlabel(x.replace("_", " "))
    ax.set_ylabel(y.replace("_", " "))
    if title:
        ax.set_title(title)
    ax.grid(alpha=0.3)
    if groups:
        ax.legend(fontsize=8)
    fig.tight_layout()
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out)
    except OSError as e:
        raise ConfigError(f"cannot write plot {str(out)!r}: {e.strerror}") from None
    finally:
        plt.close(fig)
    return out
