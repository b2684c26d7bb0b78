"""Per-iteration logging: progress.csv (flushed each row), TensorBoard, a console table."""

from __future__ import annotations

import contextlib
import csv
import math
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from optexp.errors import CheckpointError, ConfigError
from optexp.run.checkpoint import atomic_write_bytes

COLUMNS = (
    "iteration",
    "env_steps",
    "wall_time",
    "return_mean",
    "return_std",
    "episode_length_mean",
    "episodes",
    "kl",
    "kl_max",
    "entropy",
    "surrogate_gain",
    "expected_gain",
    "line_search_steps",
    "step_accepted",
    "step_fraction",
    "kl_limit",
    "cg_residual",
    "cg_iterations",
    "cg_nonpositive_curvature",
    "rejected_steps_total",
    "cg_nonpositive_total",
    "vf_explained_variance",
    "vf_loss_before",
    "vf_loss_after",
    "vf_divergence",
    "population_best",
    "elite_return_mean",
    "search_std_mean",
    "time_sampling",
    "time_policy",
    "time_value",
    "steps_per_second",
)
# what the console shows: (column, header, format)
CONSOLE = (
    ("iteration", "iter", "{:>4.0f}"),
    ("env_steps", "steps", "{:>8.0f}"),
    ("return_mean", "return", "{:>8.1f}"),
    ("episode_length_mean", "len", "{:>6.0f}"),
    ("kl", "kl", "{:>7.4f}"),
    ("entropy", "ent", "{:>6.2f}"),
    ("line_search_steps", "ls", "{:>2.0f}"),
    ("vf_explained_variance", "vf_ev", "{:>5.2f}"),
    ("steps_per_second", "st/s", "{:>6.0f}"),
    ("time_sampling", "samp", "{:>5.2f}"),
    ("time_policy", "pol", "{:>5.2f}"),
    ("time_value", "vf", "{:>5.2f}"),
)
# the population methods' (CEM, CMA-ES) own columns in place of the policy-gradient ones
CONSOLE_POPULATION = (
    ("iteration", "iter", "{:>4.0f}"),
    ("env_steps", "steps", "{:>8.0f}"),
    ("return_mean", "return", "{:>8.1f}"),
    ("episode_length_mean", "len", "{:>6.0f}"),
    ("population_best", "best", "{:>8.1f}"),
    ("elite_return_mean", "elite", "{:>8.1f}"),
    ("search_std_mean", "sigma", "{:>7.3f}"),
    ("steps_per_second", "st/s", "{:>6.0f}"),
    ("time_sampling", "samp", "{:>5.2f}"),
    ("time_policy", "pol", "{:>5.2f}"),
)


def console_columns(row: dict[str, Any]) -> tuple[tuple[str, str, str], ...]:
    """The console table's columns for a run whose first row is ``row``."""
    v = row.get("population_best")
    return CONSOLE_POPULATION if isinstance(v, int | float) and not _isnan(v) else CONSOLE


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
        start_iter: int = 0,
        show: bool = True,
        start_step: int = 0,
    ) -> None:
        self.path = run_dir / "progress.csv"
        header = list(COLUMNS)
        if start_iter > 0 and self.path.is_file():
            # append after the rows as written (a resume never rewrites them), dropping only
            # rows of iterations whose checkpoint was never written
            kept, header = progress_prefix(self.path, start_iter)
            if kept != self.path.read_bytes():
                atomic_write_bytes(self.path, kept)
        else:
            atomic_write_bytes(self.path, (",".join(COLUMNS) + "\n").encode())
        self.columns = header  # an older file keeps its own columns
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
        self.table: tuple[tuple[str, str, str], ...] | None = None  # chosen by the first row

    def log(self, row: dict[str, Any]) -> None:
        self.writer.writerow([_fmt(row.get(c)) for c in self.columns])
        self.file.flush()
        if self.tb is not None:
            step = int(row["env_steps"])  # x axis: environment steps
            for k, v in row.items():
                if k != "env_steps" and isinstance(v, int | float) and math.isfinite(v):
                    self.tb.add_scalar(k, v, step)
            self.tb.flush()
        if self.progress is not None:
            if self.table is None:
                self.table = console_columns(row)
                head = " ".join(f"{h:>{len(f.format(0))}}" for _, h, f in self.table)
                self.progress.console.print(head)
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
