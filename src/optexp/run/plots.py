"""Learning-curve plots from run folders' progress.csv."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

from optexp.run.logger import read_progress


def plot_runs(
    run_dirs: Sequence[str | Path],
    out: str | Path,
    x: str = "env_steps",
    y: str = "return_mean",
    title: str | None = None,
) -> Path:
    """Plot ``y`` against ``x`` for each run folder into one PNG; returns its path.

    Runs with the same label (env and algorithm in config.json, when present) are drawn in one
    colour, so a seed sweep reads as one curve family.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=100)
    colours: dict[str, str] = {}
    for d in run_dirs:
        d = Path(d)
        rows = [r for r in read_progress(d / "progress.csv") if not math.isnan(r.get(y, math.nan))]
        if not rows:
            continue
        label = d.name
        cfg = d / "config.json"
        if cfg.is_file():
            c = json.loads(cfg.read_text())
            label = f"{c.get('env')} {c.get('algo')}"
        if label not in colours:
            colours[label] = f"C{len(colours) % 10}"
            kw = {"label": label}
        else:
            kw = {}
        ax.plot([r[x] for r in rows], [r[y] for r in rows], color=colours[label], alpha=0.8, **kw)
    ax.set_xlabel(x.replace("_", " "))
    ax.set_ylabel(y.replace("_", " "))
    if title:
        ax.set_title(title)
    ax.grid(alpha=0.3)
    if colours:
        ax.legend(fontsize=8)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out
