"""``optexp train | evaluate | plot``: the command line, generated from :class:`TrainConfig`."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from typing import Any, NoReturn

from optexp.config import FIELD_NAMES, ConfigError, TrainConfig
from optexp.envs.base import EnvError


class _Parser(argparse.ArgumentParser):
    """argparse that reports bad input as one line and exit status 2."""

    def error(self, message: str) -> NoReturn:
        sys.stderr.write(f"optexp: error: {message} (see {self.prog} -h)\n")
        sys.exit(2)


def _add_config_flags(p: argparse.ArgumentParser) -> None:
    for f in dataclasses.fields(TrainConfig):
        flag = "--" + f.name.replace("_", "-")
        default = f.default
        help_text = f"{f.metadata.get('help', '')} (default: {default!r})"
        if isinstance(default, bool):
            p.add_argument(
                flag,
                action=argparse.BooleanOptionalAction,
                default=argparse.SUPPRESS,
                help=help_text,
            )
        elif isinstance(default, tuple):
            p.add_argument(
                flag,
                nargs="*",
                default=argparse.SUPPRESS,
                metavar="N",
                help=help_text + "; e.g. 64 64, or nothing for none",
            )
        else:
            p.add_argument(
                flag,
                type=str,
                default=argparse.SUPPRESS,
                metavar=type(default).__name__.upper(),
                help=help_text,
            )


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="optexp",
        description="TRPO, GAE and stochastic computation graphs (Schulman, Optimizing "
        "Expectations, 2016).",
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    t = sub.add_parser(
        "train",
        help="train a policy (default: TRPO + GAE on continuous cart-pole)",
        epilog="Defaults shown are the field defaults (the cart-pole's). --env selects a preset "
        "that overrides them (optexp.config.PRESETS); a --config file overrides the preset; "
        "flags override the file.",
    )
    t.add_argument(
        "--config", default=None, metavar="FILE", help="JSON or TOML file of config keys"
    )
    t.add_argument(
        "--resume", default=None, metavar="DIR", help="continue a run from its checkpoint"
    )
    _add_config_flags(t)
    e = sub.add_parser("evaluate", help="evaluate a run's policy (stochastic and mean action)")
    e.add_argument("run_dir", metavar="DIR")
    e.add_argument("--episodes", type=int, default=10)
    e.add_argument("--deterministic", action="store_true", help="only the mean action")
    e.add_argument("--stochastic", action="store_true", help="only sampled actions")
    e.add_argument("--seed", type=int, default=None)
    pl = sub.add_parser("plot", help="plot learning curves of one or more runs")
    pl.add_argument("run_dirs", nargs="+", metavar="DIR")
    pl.add_argument("--out", default="learning_curves.png", metavar="FILE.png")
    pl.add_argument("--x", default="env_steps", help="progress.csv column on the x axis")
    pl.add_argument("--y", default="return_mean", help="progress.csv column on the y axis")
    return parser


def _train(args: argparse.Namespace) -> None:
    from optexp.run.trainer import train

    overrides: dict[str, Any] = {k: v for k, v in vars(args).items() if k in FIELD_NAMES}
    res = train(resume=args.resume, config_file=args.config, **overrides)
    final = res.final_return
    print(f"run folder: {res.run_dir}  (final mean return {final:.1f})")


def _evaluate(args: argparse.Namespace) -> None:
    from optexp.run.evaluate import evaluate

    modes: tuple[str, ...] = ("stochastic", "deterministic")
    if args.deterministic and not args.stochastic:
        modes = ("deterministic",)
    elif args.stochastic and not args.deterministic:
        modes = ("stochastic",)
    res = evaluate(args.run_dir, args.episodes, modes, args.seed)
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{args.run_dir}: {args.episodes} episodes per mode")
    for col in ("mode", "return mean", "return std", "length mean"):
        table.add_column(col, justify="right")
    for mode, r in res.items():
        table.add_row(
            mode, f"{r['return_mean']:.1f}", f"{r['return_std']:.1f}", f"{r['length_mean']:.1f}"
        )
    Console().print(table)


def _plot(args: argparse.Namespace) -> None:
    from pathlib import Path

    from optexp.run.plots import plot_runs

    missing = [d for d in args.run_dirs if not (Path(d) / "progress.csv").is_file()]
    if missing:
        raise ConfigError(
            f"no progress.csv in {missing[0]!r}: pass run folders made by optexp train"
        )
    print(plot_runs(args.run_dirs, args.out, x=args.x, y=args.y))


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    try:
        {"train": _train, "evaluate": _evaluate, "plot": _plot}[args.command](args)
    except (ConfigError, EnvError) as e:
        sys.stderr.write(f"optexp: error: {e}\n")
        sys.exit(2)
    except KeyboardInterrupt:
        sys.stderr.write("optexp: interrupted; resume with optexp train --resume <run folder>\n")
        sys.exit(130)


if __name__ == "__main__":
    main()
