"""``optexp reproduce <figure>``: the thesis's figures as resumable grids."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from optexp.config import ConfigError

FIGURES = ("figure4",)


def _csv(kind: str, allowed: tuple[str, ...]):
    def parse(text: str) -> tuple[str, ...]:
        items = tuple(s for s in text.replace(",", " ").split() if s)
        bad = [s for s in items if s not in allowed]
        if bad or not items:
            raise argparse.ArgumentTypeError(
                f"unknown {kind} {bad[0] if bad else text!r}: use {', '.join(allowed)}"
            )
        return items

    return parse


def _positive(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}")
    return v


def add_reproduce_parser(sub: argparse._SubParsersAction) -> None:
    from optexp.experiments import figure4

    r = sub.add_parser(
        "reproduce",
        help="run a thesis figure as a resumable grid (runs in parallel workers; rerun to "
        "continue)",
    )
    r.add_argument("figure", choices=FIGURES, help="which figure")
    r.add_argument(
        "--scale",
        default="small",
        choices=("small", "thesis"),
        help="small: finishes in about 2 hours on 2 cores; thesis: Table 2's batches "
        "(default: small)",
    )
    r.add_argument("--seeds", type=_positive, default=5, help="seeds per setting (default: 5)")
    r.add_argument(
        "--tasks",
        type=_csv("task", figure4.TASKS),
        default=figure4.TASKS,
        help=f"comma-separated subset of {', '.join(figure4.TASKS)} (default: all)",
    )
    r.add_argument(
        "--algos",
        type=_csv("setting", figure4.SETTINGS),
        default=figure4.SETTINGS,
        help=f"comma-separated subset of {', '.join(figure4.SETTINGS)} (default: all)",
    )
    r.add_argument("--out", default=None, help="grid folder (default: figures/<figure>-<scale>)")
    r.add_argument(
        "--workers",
        type=_positive,
        default=max(1, min(2, os.cpu_count() or 1)),
        help="parallel worker processes (default: min(2, CPU cores))",
    )


def run_reproduce(args: argparse.Namespace) -> None:
    from optexp.experiments import figure4

    out = Path(args.out or f"figures/{args.figure}-{args.scale}")
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {str(out)!r} is an existing file, not a folder")
    paths = figure4.reproduce(
        out=out,
        scale=args.scale,
        seeds=args.seeds,
        tasks=args.tasks,
        settings=args.algos,
        workers=args.workers,
    )
    for what, p in paths.items():
        print(f"{what}: {p}")
