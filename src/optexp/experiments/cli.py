"""``optexp reproduce <figure>`` (the thesis's figures as resumable grids) and ``optexp pgvar``."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from optexp.errors import ConfigError

FIGURES = ("figure4", "figure8", "figure9", "figure10", "table1")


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


def _check_subset(
    kind: str,
    given: tuple[str, ...] | None,
    allowed: tuple[str, ...],
    fig: str,
    default: tuple[str, ...] | None = None,
):
    """``given`` if every item is allowed (None: ``default``, else all), else a one-line
    ConfigError."""
    if given is None:
        return allowed if default is None else default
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
        "biped getting up; table1: TRPO on seven Atari games from pixels (Table 1)",
    )
    r.add_argument(
        "--scale",
        default="small",
        choices=("small", "medium", "thesis"),
        help="small: sized to this 2-core machine (figure8 about 40 min, the others about 2 "
        "hours each); medium (figure4 only): 4× small's budget; thesis: the thesis's batches, "
        "iterations and seeds (default: small)",
    )
    r.add_argument(
        "--vf-target",
        default=None,
        choices=("monte_carlo", "td_lambda"),
        help="figure8/9/10: the value fit's targets, monte_carlo (Eq. 32, the default) or "
        "td_lambda (sec. 4.5's footnote, a labelled variant; default --out gets a -td suffix)",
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
        "many, default 20; figure9/10: default the scale's; figure4 takes none: its "
        "iterations come from --scale)",
    )
    r.add_argument(
        "--steps",
        type=_positive,
        default=None,
        help="environment steps per batch (figure8: default envs × 1000; figure9/10: default "
        "the scale's); table1: agent steps per run (default: the scale's)",
    )
    r.add_argument(
        "--games",
        type=_csv,
        default=None,
        help="table1: comma-separated subset of beam_rider, breakout, enduro, pong, qbert, "
        "seaquest, space_invaders (default: all)",
    )
    r.add_argument(
        "--sampling",
        choices=("single-path", "vine", "both"),
        default="both",
        help="table1: which of the table's TRPO rows to run (default: both)",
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
        "empirical, max-kl, cem, cma, trpo-gae, and the extras trpo-time, trpo-vf; figure9/10: "
        "lam-0, lam-0.96, lam-1, no-vf; default: all but figure4's extras)",
    )
    r.add_argument("--out", default=None, help="grid folder (default: figures/<figure>-<scale>)")
    r.add_argument(
        "--workers",
        type=_positive,
        default=max(1, min(2, os.cpu_count() or 1)),
        help="parallel worker processes (default: min(2, CPU cores))",
    )
    r.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="run the cells as local processes (default) or as Ray tasks (--workers in flight; "
        "pip install 'optexp[ray]')",
    )
    r.add_argument(
        "--ray-address",
        default="",
        help="Ray cluster address for --backend ray (e.g. from `ray start --head`; default: "
        "start a local Ray); --out must be on a file system every node sees",
    )
    r.add_argument(
        "--retry-failed",
        action="store_true",
        help="rerun cells that failed before (their error is in <cell>/failed.txt); by default "
        "they are skipped",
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
    td = getattr(args, "vf_target", None) == "td_lambda"
    out = Path(args.out or f"figures/{fig}-{args.scale}" + ("-td" if td else ""))
    if args.scale == "medium" and fig != "figure4":
        raise ConfigError(f"--scale medium is for figure4 only ({fig}: small or thesis)")
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {str(out)!r} is an existing file, not a folder")
    given = {
        "--gammas": args.gammas, "--lams": args.lams, "--envs": args.envs,
        "--steps": args.steps, "--tasks": args.tasks, "--algos": args.algos,
        "--vf-target": getattr(args, "vf_target", None),
        "--games": getattr(args, "games", None),
        "--sampling": None if getattr(args, "sampling", "both") == "both" else args.sampling,
    }  # fmt: skip
    allowed = {
        "figure4": ("--tasks", "--algos"),
        "figure8": ("--gammas", "--lams", "--envs", "--steps", "--vf-target"),
        "figure9": ("--steps", "--tasks", "--algos", "--vf-target"),
        "figure10": ("--steps", "--tasks", "--algos", "--vf-target"),
        "table1": ("--steps", "--games", "--sampling"),
    }[fig]
    vf_target = getattr(args, "vf_target", None) or "monte_carlo"
    if args.ray_address and args.backend != "ray":
        raise ConfigError("--ray-address has no effect with --backend local: add --backend ray")
    for flag, v in given.items():
        if v is not None and flag not in allowed:
            raise ConfigError(f"{flag} does not apply to {fig} (it takes {', '.join(allowed)})")
    if fig == "figure4":
        from optexp.experiments import figure4

        if args.iters is not None:
            raise ConfigError(
                "--iters does not apply to figure4: its iterations come from --scale (small or "
                "thesis)"
            )
        paths = figure4.reproduce(
            out=out,
            scale=args.scale,
            seeds=args.seeds or 5,
            tasks=_check_subset("task", args.tasks, figure4.TASKS, fig),
            settings=_check_subset(
                "setting",
                args.algos,
                (*figure4.SETTINGS, *figure4.EXTRA_SETTINGS),
                fig,
                default=figure4.SETTINGS,
            ),
            workers=args.workers,
            retry_failed=args.retry_failed,
            backend=args.backend,
            ray_address=args.ray_address,
        )
    elif fig == "table1":
        from optexp.experiments import table1

        if args.iters is not None:
            raise ConfigError("--iters does not apply to table1 (use --steps or --scale)")
        paths = table1.reproduce(
            out=out,
            scale=args.scale,
            seeds=args.seeds or 1,
            games=_check_subset("game", args.games, table1.GAMES, fig),
            samplings=table1.SAMPLINGS if args.sampling == "both" else (args.sampling,),
            steps=args.steps,
            workers=args.workers,
            retry_failed=args.retry_failed,
            backend=args.backend,
            ray_address=args.ray_address,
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
            vf_target=vf_target,
            workers=args.workers,
            retry_failed=args.retry_failed,
            backend=args.backend,
            ray_address=args.ray_address,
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
            vf_target=vf_target,
            workers=args.workers,
            retry_failed=args.retry_failed,
            backend=args.backend,
            ray_address=args.ray_address,
        )
    return paths


# ---------------------------------------------------------------------------------------------
# optexp pgvar: the policy-gradient bias/variance meter (experiments/pgvar.py) on a run's policy.

PGVAR_GAMMAS = (0.9, 0.96, 0.98, 0.99, 0.995, 1.0)
PGVAR_LAMS = (0.0, 0.5, 0.9, 0.96, 0.99, 1.0)


def add_pgvar_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "pgvar",
        help="measure the bias and variance of the GAE policy gradient over a γ × λ grid "
        "against a high-sample gradient of the undiscounted return (heat maps)",
    )
    p.add_argument(
        "--run",
        default=None,
        metavar="DIR",
        help="a run folder: its policy, value function and observation normalizer are measured "
        "(default: train a fresh cart-pole for --train-iters iterations first)",
    )
    p.add_argument(
        "--train-iters",
        type=_positive,
        default=5,
        help="without --run: cart-pole training iterations before measuring (default: 5)",
    )
    p.add_argument("--gammas", type=_floats, default=PGVAR_GAMMAS, help="γ values")
    p.add_argument("--lams", type=_floats, default=PGVAR_LAMS, help="λ values")
    p.add_argument(
        "--batches", type=_positive, default=50, help="batches for the GAE estimates (default 50)"
    )
    p.add_argument(
        "--reference-batches",
        type=_positive,
        default=200,
        help="batches for the reference gradient (default 200)",
    )
    p.add_argument(
        "--trajectories",
        type=_positive,
        default=20,
        help="trajectories per batch (default 20, the thesis's cart-pole batch)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the measurement (default 0)")
    p.add_argument(
        "--out",
        default="pgvar.png",
        help="heat-map PNG; the numbers go to the same name with .json (default: pgvar.png)",
    )


class _OnRawObs(nn.Module):
    """A network trained on normalized observations, applied to raw ones: ``net(norm(obs))``."""

    def __init__(self, *, net: nn.Module, normalizer: Any) -> None:
        super().__init__()
        self.net = net
        self.normalizer = normalizer

    def forward(self, obs: Tensor) -> Any:
        z = torch.as_tensor(self.normalizer(obs.detach().cpu().numpy()), dtype=obs.dtype)
        return self.net(z)


def _measure(run: Path, args: argparse.Namespace) -> Any:
    from optexp.agent import load_run
    from optexp.envs.make import make_env
    from optexp.experiments.pgvar import measure_pg_bias_variance
    from optexp.run.build import build

    cfg, loaded = load_run(run, "measure")
    comp = build(cfg)  # the saved num_envs: the saved sampler state holds one state per sub-env
    try:
        comp.load_state_dict(loaded.state["components"])
    finally:
        comp.env.close()
    vf = getattr(comp.algo, "vf", None)
    if vf is None:
        raise ConfigError(
            f"run {str(run)!r} has no value function (algo {cfg.algo}, sampling {cfg.sampling}, "
            f"baseline {cfg.baseline}): pgvar needs a policy-gradient run with a fitted V"
        )
    norm = comp.algo.normalizer
    env = make_env(cfg.env, args.trajectories, seed=args.seed, **cfg.env_kwargs)
    try:
        return measure_pg_bias_variance(
            policy=_OnRawObs(net=comp.algo.policy, normalizer=norm),
            value_fn=_OnRawObs(net=vf, normalizer=norm),
            env=env,
            gammas=args.gammas,
            lams=args.lams,
            num_batches=max(2, args.batches),
            reference_batches=max(2, args.reference_batches),
            seed=args.seed,
        )
    finally:
        env.close()


def run_pgvar(args: argparse.Namespace) -> None:
    import json
    import tempfile

    from optexp.experiments.pgvar import plot_pgvar

    out = Path(args.out)
    if out.suffix.lower() != ".png":
        raise ConfigError(f"--out {str(out)!r} must end in .png")
    if out.is_dir():
        raise ConfigError(f"--out {str(out)!r} is a folder")
    if args.run is not None:
        res = _measure(Path(args.run), args)
    else:
        import optexp

        with tempfile.TemporaryDirectory() as tmp:
            optexp.train(out=str(Path(tmp) / "run"), iters=args.train_iters, progress=False)
            res = _measure(Path(tmp) / "run", args)
    plot_pgvar(res, out)
    data = {
        "gammas": res.gammas.tolist(),
        "lams": res.lams.tolist(),
        "bias": res.bias.tolist(),
        "bias_noise": res.bias_noise.tolist(),
        "variance": res.variance.tolist(),
        "variance_se": res.variance_se.tolist(),
        "num_batches": res.num_batches,
        "trajectories_per_batch": res.trajectories_per_batch,
        "reference_batches": res.reference_batches,
        "mean_episode_length": res.mean_episode_length,
    }
    out.with_suffix(".json").write_text(json.dumps(data, indent=2))
    print("γ      λ      bias      (noise)   variance")
    for i, g in enumerate(res.gammas):
        for j, lm in enumerate(res.lams):
            print(
                f"{g:<6g} {lm:<6g} {res.bias[i, j]:<9.4g} ({res.bias_noise[i, j]:<7.3g}) "
                f"{res.variance[i, j]:.4g}"
            )
    print(f"plot: {out}\nnumbers: {out.with_suffix('.json')}")
