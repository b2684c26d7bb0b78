"""``train(config)``: any registered algorithm's loop, logged and resumable from any iteration.

The trainer knows no algorithm: it builds the environment and ``--algo``'s class
(:mod:`optexp.algos`), calls its ``iteration()`` (for the policy-gradient family: sample with
π_θi → V_φi(s) → advantages → policy step with V_φi → value fit to φ_i+1, sec. 4.6.1), writes one
progress row and an atomic checkpoint. Every piece of state the next iteration depends on
(parameters, optimizer moments, normalizer, environment physics and every RNG) lives in the
checkpoint, so a resumed run continues bit for bit.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from optexp.algos.base import get_algorithm
from optexp.algos.policy_gradient import make_actor  # noqa: F401  (re-exported)
from optexp.config import ConfigError, TrainConfig, make_config
from optexp.envs.make import make_env
from optexp.run.checkpoint import atomic_write_bytes, load_checkpoint, save_checkpoint
from optexp.run.logger import RunLogger, read_progress

CHECKPOINT = "checkpoints/latest.pt"


@dataclass
class Components:
    """The live objects of a run, built from a config by :func:`build`: the environment and
    the algorithm (which owns its policy, samplers, value function and optimizer state)."""

    config: TrainConfig
    env: Any
    algo: Any

    @property
    def policy(self) -> torch.nn.Module:
        return self.algo.policy

    def state_dict(self) -> dict[str, Any]:
        return self.algo.state_dict()

    def load_state_dict(self, s: dict[str, Any]) -> None:
        self.algo.load_state_dict(s)


def build(cfg: TrainConfig) -> Components:
    """Construct the environment and the ``--algo`` algorithm; all seeded from ``cfg.seed``."""
    torch.manual_seed(cfg.seed)
    env = make_env(cfg.env, cfg.num_envs, seed=cfg.seed)
    try:
        algo = get_algorithm(cfg.algo).from_config(cfg, env)
    except BaseException:
        env.close()
        raise
    return Components(cfg, env, algo)


def iteration(c: Components) -> dict[str, float]:
    """One iteration of the algorithm; its progress row without the counters, plus
    ``batch_steps`` (the environment steps it took)."""
    stats = c.algo.iteration()
    row = stats.row()
    row["batch_steps"] = float(stats.env_steps)
    return row


@dataclass
class RunResult:
    """What :func:`train` returns: the run folder and its progress rows."""

    run_dir: Path
    rows: list[dict[str, float]] = field(default_factory=list)

    @property
    def final_return(self) -> float:
        vals = [r["return_mean"] for r in self.rows if not math.isnan(r["return_mean"])]
        return vals[-1] if vals else math.nan


def _default_out(cfg: TrainConfig) -> Path:
    base = Path("runs") / f"{cfg.env}-{cfg.algo}-s{cfg.seed}"
    path, k = base, 1
    while path.exists():
        k += 1
        path = base.with_name(f"{base.name}-{k}")
    return path


def train(
    config: TrainConfig | None = None,
    *,
    resume: str | Path | None = None,
    config_file: str | Path | None = None,
    **overrides: Any,
) -> RunResult:
    """Train a policy; returns the run folder and its rows.

    Args:
        config: a full config; or build one from ``config_file`` and keyword ``overrides``
            (any :class:`~optexp.config.TrainConfig` field, e.g. ``env="Hopper-v5"``).
        resume: a run folder to continue from its last checkpoint (its config.json is used;
            ``iters`` in ``overrides`` may extend the run).
    """
    start_iter, env_steps, wall = 0, 0, 0.0
    state = None
    if resume is not None:
        run_dir = Path(resume)
        ckpt = run_dir / CHECKPOINT
        if not ckpt.is_file():
            raise ConfigError(f"cannot resume {str(run_dir)!r}: no checkpoint at {ckpt}")
        saved = json.loads((run_dir / "config.json").read_text())
        extra = {k: v for k, v in overrides.items() if k in ("iters", "progress")}
        cfg = make_config({**saved, **extra})
        state = load_checkpoint(ckpt)
        start_iter, env_steps, wall = state["next_iter"], state["env_steps"], state["wall_time"]
    else:
        cfg = config.validate() if config is not None else make_config(overrides, config_file)
        run_dir = Path(cfg.out) if cfg.out else _default_out(cfg)
        if (run_dir / CHECKPOINT).exists():
            raise ConfigError(
                f"run folder {str(run_dir)!r} already holds a run: resume it with "
                f"--resume {run_dir} or choose another --out"
            )
        cfg.out = str(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(run_dir / "config.json", json.dumps(cfg.to_dict(), indent=2).encode())
    if cfg.torch_threads > 0:
        torch.set_num_threads(cfg.torch_threads)
    c = build(cfg)
    if state is not None:
        c.load_state_dict(state["components"])
        torch.set_rng_state(state["torch_rng"])
    logger = RunLogger(run_dir, cfg.iters, start_iter, show=cfg.progress)
    try:
        for it in range(start_iter, cfg.iters):
            t0 = time.perf_counter()
            stats = iteration(c)
            wall += time.perf_counter() - t0
            n = int(stats.pop("batch_steps"))
            env_steps += n
            busy = stats["time_sampling"] + stats["time_policy"] + stats["time_value"]
            row = {
                "iteration": it,
                "env_steps": env_steps,
                "wall_time": wall,
                **stats,
                "steps_per_second": n / busy,
            }
            logger.log(row)
            last = it + 1 == cfg.iters
            reached = cfg.target_return > 0 and row["return_mean"] >= cfg.target_return
            if (it + 1) % cfg.checkpoint_every == 0 or last or reached:
                save_checkpoint(
                    run_dir / CHECKPOINT,
                    {
                        "next_iter": it + 1,
                        "env_steps": env_steps,
                        "wall_time": wall,
                        "components": c.state_dict(),
                        "torch_rng": torch.get_rng_state(),
                        "config": cfg.to_dict(),
                    },
                )
            if reached:
                break
    finally:
        logger.close()
        c.env.close()
    rows = read_progress(run_dir / "progress.csv")
    try:
        from optexp.run.plots import plot_runs

        plot_runs([run_dir], run_dir / "learning_curve.png", title=f"{cfg.env} {cfg.algo}")
    except Exception as e:  # a plot must never lose a finished run
        print(f"warning: could not plot the learning curve: {e}")
    return RunResult(run_dir, rows)
