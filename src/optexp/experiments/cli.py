"""``optexp reproduce <figure>`` (the thesis's figures as resumable grids) and ``optexp pgvar``."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from optexp.config import ConfigError

FIGURES = ("figure4", "figure8", "figure9", "figure10")


def _csv(text: str) -> tuple[str, ...]:
    items = tuple(s for s in text.replace(",", " ").split() if s)
    if not items:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list, got {text!r}")
    return items


def _floats(text: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(s) for s in _csv(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers in [0, 1], got {text!r}") from None
    bad = [v for v in vals if not 0.0 <= v <= 1.0]
    if bad:
        raise argparse.ArgumentTypeError(f"{bad[0]:g} is not in [0, 1] (in {text!r})")
    return vals


def _positive(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}")
    return v


def _check_subset(kind: str, given: tuple[str, ...] | None, allowed: tuple[str, ...], fig: str):
    """``given`` if every item is allowed (None: all), else a one-line ConfigError."""
    if given is None:
        return allowed
    bad = [s for s in given if s not in allowed]
    if bad:
        raise ConfigError(f"unknown {fig} {kind} {bad[0]!r}: use {', '.join(allowed)}")
    return given


def add_reproduce_parser(sub: argparse._SubParsersAction) -> None:
    r = sub.add_parser(
        "reproduce",
        help="run a thesis figure as a resumable grid (runs in parallel workers; rerun to "
        "continue)",
    )
    r.add_argument(
        "figure",
        choices=FIGURES,
        help="figure4: the chapter-3 optimizers; figure8: GAE on the cart-pole (λ sweep and "
        "γ × λ heat map); figure9: GAE on 3D biped and quadruped locomotion; figure10: the "
        "biped getting up",
    )
    r.add_argument(
        "--scale",
        default="small",
        choices=("small", "thesis"),
        help="small: sized to this 2-core machine (figure8 about 40 min, the others about 2 "
        "hours each); thesis: the thesis's batches, iterations and seeds (default: small)",
    )
    r.add_argument(
        "--seeds",
        type=_positive,
        default=None,
        help="seeds per setting (default: the scale's: figure4 5; figure8 5 small, 21 thesis; "
        "figure9/10 3 small, 9 biped and 5 others thesis)",
    )
    r.add_argument(
        "--iters",
        type=_positive,
        default=None,
        help="policy iterations per run (figure8: the heat map reads the return after this "
        "many, default 20; figure9/10: default the scale's)",
    )
    r.add_argument(
        "--steps",
        type=_positive,
        default=None,
        help="environment steps per batch (figure8: default envs × 1000; figure9/10: default "
        "the scale's)",
    )
    r.add_argument(
        "--gammas",
        type=_floats,
        default=None,
        help="figure8: the heat map's γ values (default 0.9,0.95,0.96,0.97,0.98,0.99,0.995,1)",
    )
    r.add_argument(
        "--lams",
        type=_floats,
        default=None,
        help="figure8: the λ values (default 0,0.5,0.8,0.9,0.92,0.96,0.98,0.99,1)",
    )
    r.add_argument(
        "--envs",
        type=_positive,
        default=None,
        help="figure8: parallel cart-poles × 1000 steps per batch (default: 5 small, 20 thesis)",
    )
    r.add_argument(
        "--tasks",
        type=_csv,
        default=None,
        help="comma-separated subset of the figure's tasks (figure4: cartpole, swimmer, "
        "hopper, walker; figure9: biped, quadruped; figure10: standup; default: all)",
    )
    r.add_argument(
        "--algos",
        type=_csv,
        default=None,
        help="comma-separated subset of the figure's settings (figure4: trpo, vine, npg, "
        "empirical, max-kl, cem, cma; figure9/10: lam-0, lam-0.96, lam-1, no-vf; default: all)",
    )
    r.add_argument("--out", default=None, help="grid folder (default: figures/<figure>-<scale>)")
    r.add_argument(
        "--workers",
        type=_positive,
        default=max(1, min(2, os.cpu_count() or 1)),
        help="parallel worker processes (default: min(2, CPU cores))",
    )


def run_reproduce(args: argparse.Namespace) -> None:
    try:
        paths = _reproduce(args)
    except ValueError as e:  # a bad grid (figure modules raise ValueError): one line, status 2
        raise ConfigError(str(e)) from None
    for what, p in paths.items():
        print(f"{what}: {p}")


def _reproduce(args: argparse.Namespace) -> dict[str, Path]:
    fig = args.figure
    out = Path(args.out or f"figures/{fig}-{args.scale}")
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {str(out)!r} is an existing file, not a folder")
    given = {
        "--gammas": args.gammas, "--lams": args.lams, "--envs": args.envs,
        "--steps": args.steps, "--tasks": args.tasks, "--algos": args.algos,
    }  # fmt: skip
    allowed = {
        "figure4": ("--tasks", "--algos"),
        "figure8": ("--gammas", "--lams", "--envs", "--steps"),
        "figure9": ("--steps", "--tasks", "--algos"),
        "figure10": ("--steps", "--tasks", "--algos"),
    }[fig]
    for flag, v in given.items():
        if v is not None and flag not in allowed:
            raise ConfigError(f"{flag} does not apply to {fig} (it takes {', '.join(allowed)})")
    if fig == "figure4":
        from optexp.experiments import figure4

        if args.iters is not None:
            raise ConfigError("--iters does not apply to figure4 (use --scale)")
        paths = figure4.reproduce(
            out=out,
            scale=args.scale,
            seeds=args.seeds or 5,
            tasks=_check_subset("task", args.tasks, figure4.TASKS, fig),
            settings=_check_subset("setting", args.algos, figure4.SETTINGS, fig),
            workers=args.workers,
        )
    elif fig == "figure8":
        from optexp.experiments import figure8

        paths = figure8.reproduce(
            out=out,
            scale=args.scale,
            seeds=args.seeds,
            iters=args.iters or figure8.DEFAULT_ITERS,
            gammas=args.gammas or figure8.GAMMAS,
            lams=args.lams or figure8.LAMBDAS,
            envs=args.envs,
            steps=args.steps,
            workers=args.workers,
        )
    else:
        from optexp.experiments import figure9

        paths = figure9.reproduce(
            figure=fig,
            out=out,
            scale=args.scale,
            seeds=args.seeds,
            tasks=_check_subset("task", args.tasks, figure9.FIGURE_TASKS[fig], fig),
            settings=_check_subset("setting", args.algos, figure9.SETTINGS, fig),
            iters=args.iters,
            steps=args.steps,
            workers=args.workers,
        )
    return paths
