"""The run's own options: which algorithm and sampler, the budget, the seed, the folder."""

from __future__ import annotations

from dataclasses import dataclass

from optexp.algos.base import algorithm_names
from optexp.options import Choice, Flag, Int, Real, Text, option
from optexp.sampling.registry import sampler_names


@dataclass(kw_only=True)
class RunOptions:
    """The run itself: what to run, for how long, where its folder is and how it is saved."""

    algo: str = option(
        "policy optimizer: trpo, npg, vpg, cem or cma (optexp.algos)",
        check=Choice(options=algorithm_names, what="algorithm"),
        default="trpo",
    )
    sampling: str = option(
        "trpo/npg/vpg sampling: single_path (sec. 3.5.1) or vine (sec. 3.5.2)",
        check=Choice(options=sampler_names, what="sampler"),
        default="single_path",
    )
    iters: int = option("policy iterations", check=Int(lo=1, hi=10**8), resumable=True, default=50)
    total_steps: int | None = option(
        "environment-step budget; sets iters = ceil(total_steps / steps_per_iter)",
        check=Int(lo=1, hi=10**12, optional=True),
        resumable=True,
        default=None,
    )
    max_env_steps: int | None = option(
        "stop after the iteration in which the run's environment steps reach this budget "
        "(iters stays the cap; for cem/cma, whose iterations take a varying number of steps)",
        check=Int(lo=1, hi=10**12, optional=True),
        default=None,
    )
    seed: int = option(
        "one seed for environments, sampling and initialization",
        check=Int(lo=0, hi=2**31 - 1),
        default=0,
    )
    out: str = option("run folder (default: runs/<env>-<algo>-s<seed>)", check=Text(), default="")
    checkpoint_every: int = option(
        "write a checkpoint every k iterations",
        check=Int(lo=1, hi=10**8),
        resumable=True,
        default=1,
    )
    keep_checkpoints: int = option(
        "keep the newest k checkpoints (older ones are deleted)",
        check=Int(lo=1, hi=1000),
        resumable=True,
        default=3,
    )
    torch_threads: int = option(
        "torch intra-op threads (0 = torch's default)", check=Int(lo=0, hi=256), default=1
    )
    target_return: float | None = option(
        "stop once an iteration's mean return reaches this (default: off)",
        check=Real(optional=True),
        resumable=True,
        default=None,
    )
    progress: bool = option(
        "show the progress bar and per-iteration table", check=Flag(), resumable=True, default=True
    )
