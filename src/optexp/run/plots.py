"""Learning-curve plots from run folders' progress.csv; seeds of one setting as mean ± s.e.

Runs form one curve only when their whole configuration agrees except the seed (and the
bookkeeping fields in :data:`NOT_SETTING`, which do not change what an iteration computes), so
different settings are never pooled as if they were seeds. ``labels`` or ``group_by`` name the
curves explicitly; each curve's runs, seeds and x range are returned (and printed by
``optexp plot``) so a script can check what was pooled.
"""

from __future__ import annotations

import json
import math
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from optexp.config import FIELD_NAMES, ConfigError, config_from_dict
from optexp.run.logger import read_progress

PLOT_SUFFIXES = (".png", ".pdf", ".svg", ".jpg", ".jpeg")
# Fields that never split a curve: the seed (what a curve averages over), where the run lives,
# how long it ran (curves are cut to their runs' common range, stated) and bookkeeping.
NOT_SETTING = (
    "seed",
    "out",
    "iters",
    "total_steps",
    "max_env_steps",
    "target_return",
    "progress",
    "checkpoint_every",
    "keep_checkpoints",
    "torch_threads",
)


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


def _config(d: Path) -> dict[str, Any] | None:
    """The run's full config (defaults filled in), or ``None`` if config.json is unreadable."""
    try:
        c = json.loads((d / "config.json").read_text())
        return config_from_dict(c, repr(str(d / "config.json"))).to_dict()
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, ConfigError, TypeError):
        return None


def _show(v: Any) -> str:
    if isinstance(v, list | tuple):
        return "[" + ",".join(map(str, v)) + "]"
    if isinstance(v, dict):
        return json.dumps(v, separators=(",", ":"), sort_keys=True)
    return str(v)


@dataclass(kw_only=True)
class Curve:
    """One drawn curve: its label, its runs (with their seeds) and the x range it covers.

    Attributes:
        label: the legend text without the ``(mean ± s.e., n seeds)`` suffix.
        runs: the run folders pooled in it, in the order given.
        seeds: each run's seed (``None`` where config.json is unreadable).
        x_range: ``(first, last)`` x value drawn.
        cut_from: the largest x any of its runs reached, when the curve was cut to the runs'
            common range (``None`` when nothing was cut).
        differs: fields whose values differ between its runs (only with ``labels`` or
            ``group_by``, which may pool them on purpose).
    """

    label: str
    runs: list[Path]
    seeds: list[int | None]
    x_range: tuple[float, float] = (math.nan, math.nan)
    cut_from: float | None = None
    differs: list[str] = field(default_factory=list)

    def describe(self, x: str) -> str:
        """One line: ``curve 'LABEL': 3 runs (seeds 0, 1, 2): A, B, C; env_steps 200..2000``."""
        seeds = ", ".join("?" if s is None else str(s) for s in self.seeds)
        n = len(self.runs)
        text = (
            f"curve {self.label!r}: {n} run{'s' if n != 1 else ''} (seed{'s' if n != 1 else ''} "
            f"{seeds}): {', '.join(map(str, self.runs))}; {x} "
            f"{_num(self.x_range[0])}..{_num(self.x_range[1])}"
        )
        if self.cut_from is not None:
            text += f" (cut from {_num(self.cut_from)} to the range all its runs reached)"
        if self.differs:
            text += f"; its runs differ in {', '.join(self.differs)}"
        return text


def _num(v: float) -> str:
    return str(int(v)) if math.isfinite(v) and v == int(v) else f"{v:g}"


@dataclass(kw_only=True)
class PlotResult:
    """What :func:`plot_runs` drew: the image and its curves."""

    path: Path
    curves: list[Curve]


def group_runs(
    run_dirs: Sequence[str | Path],
    labels: Sequence[str] | None = None,
    group_by: Sequence[str] | None = None,
) -> list[Curve]:
    """Group run folders into curves (see the module docstring); refuse what would mislead.

    Args:
        run_dirs: the run folders, in legend order (a curve appears where its first run is).
        labels: one label per run folder; runs with the same label form one curve.
        group_by: config fields; runs agreeing on these fields form one curve.

    Raises:
        ConfigError: a folder given twice, the same seed twice in one curve, a bad
            ``group_by`` field or a ``labels`` list of the wrong length.
    """
    dirs = [Path(d) for d in run_dirs]
    if labels is not None and group_by is not None:
        raise ConfigError("give --label or --group-by, not both")
    if labels is not None and len(labels) != len(dirs):
        raise ConfigError(
            f"--label needs one label per run folder: got {len(labels)} labels for "
            f"{len(dirs)} folders"
        )
    if group_by is not None:
        bad = [g for g in group_by if g not in FIELD_NAMES]
        if bad or not group_by:
            raise ConfigError(
                f"--group-by {bad[0] if bad else '(nothing)'!r} is not a config field: use "
                "config keys, e.g. --group-by env algo sampling"
            )
    seen: dict[Path, Path] = {}
    for d in dirs:
        key = d.resolve()
        if key in seen:
            raise ConfigError(f"run folder {str(d)!r} is given twice: give each run once")
        seen[key] = d
    configs = [_config(d) for d in dirs]
    setting = [f for f in FIELD_NAMES if f not in NOT_SETTING]

    def key_of(i: int) -> Any:
        c = configs[i]
        if labels is not None:
            return ("label", labels[i])
        if c is None:
            return ("folder", str(dirs[i]))
        fields_ = list(group_by) if group_by is not None else setting
        return tuple(json.dumps(c[f], sort_keys=True) for f in fields_)

    members: dict[Any, list[int]] = {}
    for i in range(len(dirs)):
        members.setdefault(key_of(i), []).append(i)

    def common(idx: list[int]) -> dict[str, Any]:
        """The setting fields on which all runs of ``idx`` agree."""
        cs = [configs[i] for i in idx]
        if any(c is None for c in cs):
            return {}
        first = cs[0]
        assert first is not None
        return {f: first[f] for f in setting if all(c[f] == first[f] for c in cs)}  # type: ignore[index]

    shared = [common(idx) for idx in members.values()]
    # fields that tell the curves apart: agreed on inside each curve, different between them
    telling = [
        f
        for f in setting
        if f not in ("env", "algo")
        and all(f in s for s in shared)
        and len({json.dumps(s[f], sort_keys=True) for s in shared}) > 1
    ]
    curves = []
    for (key, idx), s in zip(members.items(), shared, strict=True):
        seeds = [None if configs[i] is None else configs[i]["seed"] for i in idx]  # type: ignore[index]
        if key[0] == "label":
            label = key[1]
        elif key[0] == "folder":
            label = dirs[idx[0]].name
        else:
            head = [str(s.get("env", "(several envs)")), str(s.get("algo", "(several algos)"))]
            label = " ".join(head + [f"{f}={_show(s[f])}" for f in telling])
        dup = {x for x in seeds if x is not None and seeds.count(x) > 1}
        if dup:
            twice = [str(dirs[i]) for i in idx if seeds[idx.index(i)] in dup]
            raise ConfigError(
                f"curve {label!r} would hold seed {min(dup)} more than once ({', '.join(twice)}): "
                "copies of one seed are not independent runs; plot each seed once, or give "
                "them different --label"
            )
        differs = [f for f in setting if f not in s] if configs[idx[0]] is not None else []
        if key[0] == "folder":
            differs = []
        curves.append(Curve(label=label, runs=[dirs[i] for i in idx], seeds=seeds, differs=differs))
    return curves


def plot_runs(
    run_dirs: Sequence[str | Path],
    out: str | Path,
    x: str = "env_steps",
    y: str = "return_mean",
    title: str | None = None,
    labels: Sequence[str] | None = None,
    group_by: Sequence[str] | None = None,
) -> PlotResult:
    """Plot ``y`` against ``x`` for run folders into one image.

    Runs are grouped by :func:`group_runs`: a curve of several runs (seeds) is drawn as their
    mean with a ± one standard error band (:func:`mean_and_stderr`) over the x range all of
    them reached (the cut is stated in the legend and in :attr:`Curve.cut_from`), a single
    run as its curve. Curves pooling runs whose settings differ (only possible with
    ``labels``/``group_by``) get a warning on stderr.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = check_plot_out(out)
    curves = group_runs(run_dirs, labels, group_by)
    data: dict[Path, tuple[np.ndarray, np.ndarray]] = {}
    for d in (r for c in curves for r in c.runs):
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
            data[d] = (np.array([r[x] for r in rows]), np.array([r[y] for r in rows]))
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=100)
    drawn = []
    for i, curve in enumerate(curves):
        colour = f"C{i % 10}"
        xy = [data[r] for r in curve.runs if r in data]
        if not xy:
            continue
        drawn.append(curve)
        if curve.differs:
            sys.stderr.write(
                f"optexp: warning: curve {curve.label!r} pools runs whose settings differ in "
                f"{', '.join(curve.differs)}\n"
            )
        if len(xy) == 1:
            curve.x_range = (float(xy[0][0][0]), float(xy[0][0][-1]))
            ax.plot(*xy[0], color=colour, label=curve.label)
            continue
        gx, mean, se = mean_and_stderr([c[0] for c in xy], [c[1] for c in xy])
        reach = max(float(c[0][-1]) for c in xy)
        curve.x_range = (float(gx[0]), float(gx[-1]))
        text = f"{curve.label} (mean ± s.e., {len(xy)} seeds"
        if reach > gx[-1]:
            curve.cut_from = reach
            text += f"; cut at {_num(float(gx[-1]))} {x.replace('_', ' ')}"
        ax.plot(gx, mean, color=colour, label=text + ")")
        ax.fill_between(gx, mean - se, mean + se, color=colour, alpha=0.25, linewidth=0)
    ax.set_xlabel(x.replace("_", " "))
    ax.set_ylabel(y.replace("_", " "))
    if title:
        ax.set_title(title)
    ax.grid(alpha=0.3)
    if drawn:
        ax.legend(fontsize=8)
    fig.tight_layout()
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out)
    except OSError as e:
        raise ConfigError(f"cannot write plot {str(out)!r}: {e.strerror}") from None
    finally:
        plt.close(fig)
    return PlotResult(path=out, curves=drawn)
