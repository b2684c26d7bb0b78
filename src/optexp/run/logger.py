"""Per-iteration logging: progress.csv (flushed each row), TensorBoard, a console table.

The columns are not listed here: they come from statistics records (fields made with
:func:`optexp.data.stat`): the trainer's :class:`RunProgress`, the run's algorithm's
``stats_types`` (episodes, its step rule's record, value fit, population...) and the trainer's
:class:`StageTimes` (:func:`columns_for`). The console shows the columns that declare a header.
"""

from __future__ import annotations

import contextlib
import csv
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from optexp.data import Column, EpisodeStats, columns_of, stat
from optexp.errors import CheckpointError, ConfigError
from optexp.run.checkpoint import atomic_write_bytes


@dataclass(frozen=True, kw_only=True)
class RunProgress:
    """The trainer's columns before the algorithm's (each a :func:`~optexp.data.stat`)."""

    iteration: int = stat("iteration index, from 0", console=("iter", "{:>4.0f}"))
    env_steps: int = stat("environment steps so far (cumulative)", console=("steps", "{:>8.0f}"))
    wall_time: float = stat("seconds of training so far (cumulative, resumes included)")


@dataclass(frozen=True, kw_only=True)
class StageTimes:
    """The trainer's columns after the algorithm's: seconds in each stage of this iteration."""

    time_sampling: float = stat("seconds sampling", console=("samp", "{:>5.2f}"))
    time_policy: float = stat("seconds in the policy step", console=("pol", "{:>5.2f}"))
    time_value: float = stat("seconds fitting the value function", console=("vf", "{:>5.2f}"))
    steps_per_second: float = stat(
        "this iteration's environment steps / (time_sampling + time_policy + time_value)",
        console=("st/s", "{:>6.0f}"),
    )


def is_timing(column: str) -> bool:
    """Whether a column measures time, so that two runs with the same seed may differ in it:
    ``wall_time``, ``steps_per_second`` and every ``time_*`` column."""
    return column in ("wall_time", "steps_per_second") or column.startswith("time_")


def columns_for(algo: object) -> tuple[Column, ...]:
    """progress.csv's columns for a run of ``algo``: :class:`RunProgress`, then the columns of
    ``algo.stats_types`` (:class:`~optexp.data.EpisodeStats` where it declares none), then
    :class:`StageTimes`."""
    types = getattr(algo, "stats_types", (EpisodeStats,))
    return columns_of(RunProgress, *types, StageTimes)


def read_progress(path: Path) -> list[dict[str, float]]:
    """Rows of a progress.csv as floats (empty cells become NaN).

    Raises :class:`~optexp.config.ConfigError` (one line) for a file that is not one.
    """
    if not path.is_file():
        return []
    try:
        with path.open(newline="", encoding="utf-8") as f:
            rows = [
                {k: float(v) if v not in ("", None) else math.nan for k, v in r.items()}
                for r in csv.DictReader(f)
            ]
    except (ValueError, TypeError, UnicodeDecodeError, csv.Error):
        raise ConfigError(f"{str(path)!r} is not a valid progress.csv (numbers only)") from None
    if rows and ("iteration" not in rows[0] or None in rows[0]):
        raise ConfigError(f"{str(path)!r} is not a valid progress.csv (no iteration column)")
    return rows


def progress_prefix(path: Path, start_iter: int) -> tuple[bytes, list[str]]:
    """The bytes of ``path`` up to the rows of iterations ``0 .. start_iter-1``, and its header.

    A resume from a checkpoint that has done ``start_iter`` iterations keeps these bytes as they
    are and appends after them; later rows (iterations whose checkpoint was never written, or a
    row cut short by a kill) are dropped.

    Raises:
        CheckpointError: the file is missing or does not hold exactly one row for each of the
            iterations ``0 .. start_iter-1`` (resuming would lose or duplicate rows).
    """
    where = f"{str(path)!r}"
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise CheckpointError(
            f"{where} is missing but the newest checkpoint has done {start_iter} iterations: "
            "restore progress.csv (resuming would lose its rows), or start a new run"
        ) from None
    except OSError as e:
        raise CheckpointError(f"cannot read {where}: {e.strerror}") from None
    lines = data.splitlines(keepends=True)
    if not lines or not lines[0].endswith(b"\n"):
        raise CheckpointError(f"{where} has no header line: restore it, or start a new run")
    header = lines[0].decode("utf-8", errors="replace").strip().split(",")
    end, iters = len(lines[0]), []
    for line in lines[1:]:
        if not line.endswith(b"\n"):
            break  # cut short by a kill: never a finished row
        try:
            k = float(line.split(b",", 1)[0])
        except ValueError:
            raise CheckpointError(f"{where} is not a valid progress.csv (numbers only)") from None
        if k >= start_iter:
            break
        iters.append(k)
        end += len(line)
    if iters != list(range(start_iter)):
        raise CheckpointError(
            f"{where} holds rows for {len(iters)} of the {start_iter} iterations the newest "
            "checkpoint has done (it was edited or cut): restore it (resuming would lose rows), "
            "or start a new run"
        )
    return data[:end], header


class RunLogger:
    """Writes one row per iteration to ``progress.csv`` (and TensorBoard) and shows it.

    Args:
        run_dir: the run folder.
        total_iters: for the progress bar.
        columns: progress.csv's columns, in order (:func:`columns_for` the run's algorithm);
            the console table shows those that declare a console header. A resume appends
            with the file's own header: a declared column it lacks is not written (a one-line
            note says so), one of its columns that is not declared gets empty cells.
        start_iter: on resume, the rows before this iteration are kept byte for byte and new
            rows are appended; rows at or past it are dropped first (they belong to an
            iteration whose checkpoint was never written); see :func:`progress_prefix`.
        show: print the progress bar and table.
        start_step: environment steps done before ``start_iter`` (TensorBoard's x axis is
            environment steps, so a resume purges the events written after this step).
    """

    def __init__(
        self,
        *,
        run_dir: Path,
        total_iters: int,
        columns: Sequence[Column] = columns_of(RunProgress, EpisodeStats, StageTimes),
        start_iter: int = 0,
        show: bool = True,
        start_step: int = 0,
    ) -> None:
        self.path = run_dir / "progress.csv"
        self.declared = [c.name for c in columns]
        self.table = tuple((c.name, *c.console) for c in columns if c.console is not None)
        header = list(self.declared)
        if start_iter > 0 and self.path.is_file():
            # append after the rows as written (a resume never rewrites them), dropping only
            # rows of iterations whose checkpoint was never written
            kept, header = progress_prefix(self.path, start_iter)
            if kept != self.path.read_bytes():
                atomic_write_bytes(self.path, kept)
        else:
            atomic_write_bytes(self.path, (",".join(header) + "\n").encode())
        self.columns = header  # an older file keeps its own columns
        missing = [c for c in self.declared if c not in header]
        if missing:  # a column this version adds is not recorded in an older file, and says so
            sys.stderr.write(
                f"optexp: note: {str(self.path)!r} has no column {', '.join(missing)} (an "
                "earlier version wrote it): the resumed run keeps its columns, so "
                f"{'that figure is' if len(missing) == 1 else 'those figures are'} not "
                "recorded\n"
            )
        self.file = self.path.open("a", newline="")
        self.writer = csv.writer(self.file, lineterminator="\n")
        self.tb = None
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(run_dir / "events"), purge_step=start_step)
        except ImportError:
            pass
        self.console = _Console(stderr=False, highlight=False)
        self.show = show
        self.progress: Progress | None = None
        if show:
            self.progress = Progress(
                TextColumn("[bold]training"),
                BarColumn(),
                TextColumn("{task.completed}/{task.total}"),
                TimeElapsedColumn(),
                TimeRemainingColumn(),
                console=self.console,
                transient=True,
            )
            self.task = self.progress.add_task("train", total=total_iters, completed=start_iter)
            self.progress.start()
            head = " ".join(f"{h:>{len(f.format(0))}}" for _, h, f in self.table)
            self.progress.console.print(head)

    def log(self, row: dict[str, Any]) -> None:
        """Append one row (its keys: declared columns; a missing one is an empty cell)."""
        unknown = sorted(set(row) - set(self.declared))
        if unknown:
            raise ValueError(
                f"statistics {unknown} are no progress.csv column of this run: declare them "
                "with optexp.data.stat in a statistics record of the algorithm's stats_types"
            )
        self.writer.writerow([_fmt(row.get(c)) for c in self.columns])
        self.file.flush()
        if self.tb is not None:
            step = int(row["env_steps"])  # x axis: environment steps
            for k, v in row.items():
                if k != "env_steps" and isinstance(v, int | float) and math.isfinite(v):
                    self.tb.add_scalar(k, v, step)
            self.tb.flush()
        if self.progress is not None:
            cells = []
            for c, _, f in self.table:
                v = row.get(c, math.nan)
                cells.append(
                    f.format(v)
                    if v is not None and not _isnan(v)
                    else " " * (len(f.format(0)) - 1) + "-"
                )
            self.progress.console.print(" ".join(cells))
            self.progress.advance(self.task)

    def close(self) -> None:
        """Stop the progress bar and close the files (safe to call twice)."""
        if self.progress is not None:
            self.progress.stop()
            self.progress = None
        self.file.close()
        if self.tb is not None:
            self.tb.close()
            self.tb = None


class _Console(Console):
    """rich's Console, but a closed output pipe raises ``BrokenPipeError`` (the trainer stops
    the run like a signal: message, exit 141) instead of rich's silent ``SystemExit(1)``."""

    def on_broken_pipe(self) -> None:
        with contextlib.suppress(SystemExit):
            super().on_broken_pipe()  # quiet, and stdout pointed at /dev/null
        raise BrokenPipeError(32, "the output pipe was closed")


def _isnan(v: Any) -> bool:
    return isinstance(v, float) and math.isnan(v)


def _fmt(v: Any) -> str:
    if v is None or _isnan(v):
        return ""
    if isinstance(v, float):
        return repr(v)
    return str(v)
