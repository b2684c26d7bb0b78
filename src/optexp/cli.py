"""``optexp train | evaluate | plot | presets | export | reproduce | pgvar``: the command line.

The train flags are generated from :class:`TrainConfig` (help text, choices and constraint from
each field's metadata). Every bad input ends as one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any, NoReturn

from optexp.config import (
    FIELD_NAMES,
    GENERIC_PRESET,
    PRESETS,
    RESUMABLE,
    ConfigError,
    TrainConfig,
    _default,
    constraint,
    make_config,
    named_presets,
)
from optexp.errors import OptexpError


class _Parser(argparse.ArgumentParser):
    """argparse that reports bad input as one line and exit status 2."""

    def error(self, message: str) -> NoReturn:
        sys.stderr.write(f"optexp: error: {message} (see {self.prog} -h)\n")
        sys.exit(2)


def _group_envs(envs: list[str]) -> str:
    mujoco = [e for e in envs if e.endswith("-v5")]
    if len(mujoco) > 3:
        rest = [e for e in envs if e not in mujoco]
        return ", ".join([*rest, "the MuJoCo tasks"])
    return ", ".join(envs)


def default_text(name: str) -> str:
    """The defaults that apply to field ``name``: the field's, then each preset's."""
    base = _default(name)
    show = lambda v: (
        "none"
        if v is None or v == ()
        else (" ".join(map(str, v)) if isinstance(v, tuple) else str(v))
    )
    by_value: dict[Any, list[str]] = {}
    for env, preset in PRESETS.items():
        if name in preset and preset[name] != base:
            by_value.setdefault(preset[name], []).append(env)
    parts = [f"default: {show(base)}"]
    generic = GENERIC_PRESET.get(name, base)
    for value, envs in by_value.items():
        tail = " and any other Gymnasium id" if value == generic else ""
        parts.append(f"{show(value)} for {_group_envs(envs)}{tail}")
    if generic != base and generic not in by_value:
        parts.append(f"{show(generic)} for any other Gymnasium id")
    return "; ".join(parts)


def _add_config_flags(p: argparse.ArgumentParser) -> None:
    for f in dataclasses.fields(TrainConfig):
        flag = "--" + f.name.replace("_", "-")
        check = constraint(f.name)
        help_text = f"{f.metadata.get('help', '')} ({check.describe()}; {default_text(f.name)})"
        if isinstance(_default(f.name), bool):
            p.add_argument(
                flag,
                action=argparse.BooleanOptionalAction,
                default=argparse.SUPPRESS,
                help=help_text,
            )
        elif isinstance(_default(f.name), tuple):
            p.add_argument(
                flag,
                nargs="*",
                default=argparse.SUPPRESS,
                metavar="N",
                help=help_text + "; e.g. 64 64, or nothing for none",
            )
        else:
            p.add_argument(
                flag, type=str, default=argparse.SUPPRESS, metavar=check.metavar(), help=help_text
            )


def _version() -> str:
    from optexp import __version__

    return __version__


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="optexp",
        description="TRPO, GAE and stochastic computation graphs (Schulman, Optimizing "
        "Expectations, 2016).",
    )
    parser.add_argument("--version", action="version", version=f"optexp {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    t = sub.add_parser(
        "train",
        help="train a policy (default: TRPO + GAE on continuous cart-pole)",
        description="Train a policy. Precedence: field defaults < the environment's preset < "
        "--config file < flags; --print-config shows the result.",
        epilog="Each flag's help gives the field default and the presets' values "
        "(optexp presets lists them).",
    )
    t.add_argument(
        "--config",
        default=None,
        metavar="FILE|NAME",
        help="a .toml or .json file of config keys, or a preset name (optexp presets)",
    )
    t.add_argument(
        "--resume",
        default=None,
        metavar="DIR",
        help="continue a run from its newest good checkpoint; only "
        + ", ".join("--" + k.replace("_", "-") for k in RESUMABLE)
        + " may change (the options declared resumable; written to config.json and the run's "
        "changes.log; a change that would not make a finished run continue is refused); "
        "--target-return none clears a target",
    )
    t.add_argument(
        "--print-config",
        action="store_true",
        help="print the effective config (after preset, file and flags) as JSON and exit",
    )
    _add_config_flags(t)
    e = sub.add_parser("evaluate", help="evaluate a run's policy (stochastic and mean action)")
    e.add_argument("run_dir", metavar="DIR", help="a run folder made by optexp train")
    e.add_argument("--episodes", type=int, default=10, help="episodes per mode (default: 10)")
    e.add_argument("--deterministic", action="store_true", help="only the mean action")
    e.add_argument("--stochastic", action="store_true", help="only sampled actions")
    e.add_argument(
        "--seed", type=int, default=None, help="evaluation seed (default: the run's seed + 1000003)"
    )
    e.add_argument(
        "--video",
        default=None,
        metavar="FILE",
        help="also record deterministic episodes to FILE (.mp4 or .gif; MuJoCo renders "
        "headless with MUJOCO_GL=egl, the default, or osmesa)",
    )
    e.add_argument(
        "--video-episodes",
        type=int,
        default=1,
        metavar="N",
        help="episodes in the video (default: 1)",
    )
    pl = sub.add_parser(
        "plot",
        help="plot learning curves; several seeds of one setting as mean ± s.e.",
        description="Plot learning curves. Runs form one curve only when their config.json "
        "agrees on every field but the seed (and iters, total_steps, target_return, out and "
        "bookkeeping); the legend names the fields that differ between curves. A curve of "
        "several seeds is their mean ± one standard error over the x range all of them "
        "reached (the cut is stated). One line per curve names its runs.",
    )
    pl.add_argument("run_dirs", nargs="+", metavar="DIR", help="run folders")
    pl.add_argument(
        "--out",
        default="learning_curves.png",
        metavar="FILE",
        help="image file: .png, .pdf, .svg or .jpg (default: learning_curves.png)",
    )
    pl.add_argument(
        "--x", default="env_steps", help="progress.csv column on the x axis (default: env_steps)"
    )
    pl.add_argument(
        "--y",
        default="return_mean",
        help="progress.csv column on the y axis (default: return_mean)",
    )
    pl.add_argument("--title", default=None, help="plot title (default: none)")
    pl.add_argument(
        "--label",
        nargs="+",
        default=None,
        metavar="NAME",
        help="one legend label per DIR, in order; runs with the same label form one curve "
        "(default: runs form one curve when their whole config but the seed agrees)",
    )
    pl.add_argument(
        "--group-by",
        nargs="+",
        default=None,
        metavar="FIELD",
        help="config fields: runs that agree on these form one curve (e.g. env algo "
        "sampling; pooled runs whose other settings differ are named in a warning)",
    )
    sub.add_parser("presets", help="list the per-environment presets and the named preset files")
    x = sub.add_parser(
        "export", help="export a run's deterministic policy (normalizer included) for deployment"
    )
    x.add_argument("run_dir", metavar="DIR", help="a run folder made by optexp train")
    x.add_argument(
        "out", metavar="FILE.pt2", help="output file; load with torch.export.load(FILE).module()"
    )
    from optexp.experiments.cli import add_pgvar_parser, add_reproduce_parser

    add_reproduce_parser(sub)
    add_pgvar_parser(sub)
    return parser


def _config_overrides(args: argparse.Namespace) -> dict[str, Any]:
    return {k: v for k, v in vars(args).items() if k in FIELD_NAMES}


def _train(args: argparse.Namespace) -> None:
    overrides = _config_overrides(args)
    if "out" in overrides and not str(overrides["out"]).strip():
        raise ConfigError(
            f"--out {overrides['out']!r} is empty: give a folder, or leave --out out for the "
            "default runs/<env>-<algo>-s<seed>"
        )
    if args.print_config:
        print(json.dumps(_effective_config(args, overrides).to_dict(), indent=2))
        return
    from optexp.run.trainer import train

    res = train(resume=args.resume, config_file=args.config, **overrides)
    final = res.final_return
    print(f"run folder: {res.run_dir}  (final mean return {final:.1f})")


def _effective_config(args: argparse.Namespace, overrides: dict[str, Any]) -> TrainConfig:
    if args.resume is None:
        cfg = make_config(overrides, args.config)
        if not cfg.out:
            from optexp.run.run_dir import default_run_dir

            cfg.out = str(default_run_dir(cfg.env, cfg.algo, cfg.seed))
        return cfg
    from optexp.run import run_dir as rd
    from optexp.run.checkpoint import load_latest
    from optexp.run.resume import apply_resume_overrides, check_consistent

    if args.config is not None:
        raise ConfigError("--config cannot be combined with --resume")
    path = Path(args.resume)
    rd.check_run_dir(path, "resume")
    cfg = check_consistent(path, rd.read_config_json(path), load_latest(path))
    return apply_resume_overrides(path, cfg, overrides, log=False)[0]


def _evaluate(args: argparse.Namespace) -> None:
    from optexp.run.evaluate import check_renders, check_video_path, evaluate, record_video

    if args.video is not None:
        check_video_path(args.video)
        if not 1 <= args.video_episodes <= 1000:
            raise ConfigError(f"--video-episodes must be in [1, 1000], got {args.video_episodes}")
        from optexp.agent import load

        cfg = load(args.run_dir).config
        check_renders(cfg.env, cfg.env_kwargs)  # a missing renderer fails before any episode
    modes: tuple[str, ...] = ("stochastic", "deterministic")
    if args.deterministic and not args.stochastic:
        modes = ("deterministic",)
    elif args.stochastic and not args.deterministic:
        modes = ("stochastic",)
    res = evaluate(args.run_dir, args.episodes, modes, args.seed)
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{args.run_dir}: {args.episodes} episodes per mode")
    for col in ("mode", "return mean", "return std", "length mean", "ended by termination"):
        table.add_column(col, justify="right")
    for mode, r in res.items():
        table.add_row(
            mode,
            f"{r['return_mean']:.1f}",
            f"{r['return_std']:.1f}",
            f"{r['length_mean']:.1f}",
            f"{r['falls']:.0f}",
        )
    Console().print(table)
    if args.video is not None:
        from optexp.agent import load

        info = record_video(load(args.run_dir), args.video, args.video_episodes)
        print(f"video: {info['path']} ({info['frames']} frames)")


def _plot(args: argparse.Namespace) -> None:
    from optexp.run import run_dir as rd
    from optexp.run.plots import check_plot_out, plot_runs

    check_plot_out(args.out)
    from optexp.config import config_from_dict

    for d in args.run_dirs:
        rd.check_run_dir(Path(d), "plot")
        config_from_dict(rd.read_config_json(Path(d)), repr(str(Path(d) / rd.CONFIG)))
        if not (Path(d) / "progress.csv").is_file():
            raise ConfigError(f"cannot plot {d!r}: it has no progress.csv yet")
    res = plot_runs(
        args.run_dirs,
        args.out,
        x=args.x,
        y=args.y,
        title=args.title,
        labels=args.label,
        group_by=args.group_by,
    )
    for curve in res.curves:
        print(curve.describe(args.x))
    print(res.path)


def _presets(args: argparse.Namespace) -> None:
    from optexp.config.presets import algo_additions, preset_source

    print(
        "Per-environment presets, as the flags that set them (applied under --config and "
        "flags; any other id gets the generic one):"
    )
    for env, p in [*PRESETS.items(), ("(any other Gymnasium id)", GENERIC_PRESET)]:
        keys = " ".join(_as_flag(k, v) for k, v in p.items()) or "(field defaults)"
        print(f"  {env:<28} {keys}")
        if not env.startswith("("):
            for algo, extra in algo_additions(env).items():
                flags = " ".join(_as_flag(k, v) for k, v in extra.items())
                print(f"  {'':<28} {algo} adds: {flags}")
            print(f"  {'':<28} (gets {preset_source(env)}; config/defaults.toml)")
    named = named_presets()
    print("\nNamed presets (optexp train --config NAME; copy a file to edit it):")
    if not named:
        print("  (none)")
    for name, (path, desc) in named.items():
        print(f"  {name:<28} {desc}")
        print(f"  {'':<28} {path.resolve()}")


def _as_flag(name: str, v: Any) -> str:
    """A preset value as the flag that sets it: ``--policy-hidden 64 64``, ``--no-progress``."""
    flag = "--" + name.replace("_", "-")
    if isinstance(v, bool):
        return flag if v else "--no-" + name.replace("_", "-")
    if isinstance(v, tuple):
        return " ".join([flag, *map(str, v)])
    return f"{flag} {v}"


def _export(args: argparse.Namespace) -> None:
    from optexp.agent import load

    out = Path(args.out)
    if out.suffix != ".pt2":
        raise ConfigError(f"export file {str(out)!r} must end in .pt2 (a torch.export program)")
    if out.is_dir():
        raise ConfigError(f"export file {str(out)!r} is a folder")
    from optexp.run.evaluate import can_create_in

    folder = out.absolute().parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir() or not can_create_in(folder):
        raise ConfigError(f"cannot write {str(out)!r}: folder {str(folder)!r} is not writable")
    agent = load(args.run_dir)
    try:
        path = agent.export(out)
    except OSError as e:
        raise ConfigError(f"cannot write {str(out)!r}: {e.strerror}") from None
    except RuntimeError as e:  # torch's zip writer reports a failed open as RuntimeError
        first = (str(e).splitlines() or [""])[0]
        raise ConfigError(f"cannot write {str(out)!r}: {first}") from None
    shape = ", ".join(["B", *map(str, agent.obs_shape)])  # [B, *obs_shape]
    print(f"exported: {path} (obs [{shape}] float32 -> deterministic action)")


def _reproduce(args: argparse.Namespace) -> None:
    from optexp.experiments.cli import run_reproduce

    run_reproduce(args)


def _pgvar(args: argparse.Namespace) -> None:
    from optexp.experiments.cli import run_pgvar

    run_pgvar(args)


def _quiet_stdout(e: BaseException) -> None:
    """After a broken pipe, point stdout at /dev/null so Python's final flush is silent."""
    import os

    if exit_status(e) == 141:
        with contextlib.suppress(OSError, ValueError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


def exit_status(e: BaseException) -> int:
    """128 + the signal that stopped the command (130 Ctrl-C, 143 SIGTERM, 141 broken pipe)."""
    from optexp.run.signals import exit_status as status

    return status(e)


def main(argv: list[str] | None = None) -> None:
    from optexp.run.trainer import RunInterrupted

    args = build_parser().parse_args(argv)
    commands = {
        "train": _train,
        "evaluate": _evaluate,
        "plot": _plot,
        "presets": _presets,
        "export": _export,
        "reproduce": _reproduce,
        "pgvar": _pgvar,
    }
    try:
        commands[args.command](args)
    except OptexpError as e:
        sys.stderr.write(f"optexp: error: {e}\n")
        sys.exit(2)
    except RunInterrupted as e:
        _quiet_stdout(e)
        sys.exit(exit_status(e))  # train() printed the run folder and the resume command
    except (KeyboardInterrupt, BrokenPipeError) as e:
        _quiet_stdout(e)
        from optexp.run.signals import signal_name, signum_of

        what = "interrupted" if exit_status(e) == 130 else f"stopped by {signal_name(signum_of(e))}"
        sys.stderr.write(f"optexp: {what}\n")
        sys.exit(exit_status(e))


if __name__ == "__main__":
    main()
