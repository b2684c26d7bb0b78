"""``train(config)``: the GAE + TRPO loop of thesis sec. 4.6.1, resumable from any iteration.

One iteration: sample with π_θi → V_φi(s) → GAE (Eq. 26) → policy step (Eq. 35) with V_φi →
value fit to φ_i+1 (Eq. 33-34) → one progress row → an atomic checkpoint. Every piece of state
the next iteration depends on (parameters, optimizer moments, normalizer, environment physics
and every RNG) lives in the checkpoint, so a resumed run continues bit for bit.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from optexp.advantages import gae
from optexp.algos.trpo import TRPO
from optexp.config import ConfigError, TrainConfig, make_config
from optexp.envs.base import VecEnv
from optexp.envs.make import make_env
from optexp.normalization import Identity, Normalizer, RunningNormalizer
from optexp.policies import make_policy
from optexp.run.checkpoint import atomic_write_bytes, load_checkpoint, save_checkpoint
from optexp.run.logger import RunLogger, read_progress
from optexp.sampling.single_path import SinglePathSampler
from optexp.values import ValueFitter, ValueFunction

CHECKPOINT = "checkpoints/latest.pt"


@dataclass
class Components:
    """The live objects of a run, built from a config by :func:`build`."""

    config: TrainConfig
    env: Any
    policy: torch.nn.Module
    vf: ValueFunction
    sampler: SinglePathSampler
    algo: TRPO
    fitter: ValueFitter

    def state_dict(self) -> dict[str, Any]:
        return {
            "policy": self.policy.state_dict(),
            "vf": self.vf.state_dict(),
            "sampler": self.sampler.get_state(),
            "algo": self.algo.state_dict(),
            "fitter": self.fitter.state_dict(),
        }

    def load_state_dict(self, s: dict[str, Any]) -> None:
        self.policy.load_state_dict(s["policy"])
        self.vf.load_state_dict(s["vf"])
        self.sampler.set_state(s["sampler"])
        self.algo.load_state_dict(s["algo"])
        self.fitter.load_state_dict(s["fitter"])


def make_actor(cfg: TrainConfig, env: VecEnv) -> tuple[torch.nn.Module, Normalizer]:
    """The policy network and the observation normalizer the config describes for ``env``."""
    obs_space = env.single_observation_space
    policy = make_policy(obs_space, env.single_action_space, cfg.policy_hidden, cfg.log_std_init)
    dim = int(obs_space.shape[0])
    normalizer: Normalizer = (
        RunningNormalizer(dim, clip=cfg.obs_clip) if cfg.normalize_obs else Identity()
    )
    return policy, normalizer


def build(cfg: TrainConfig) -> Components:
    """Construct environment, networks, sampler and optimizers; all seeded from ``cfg.seed``."""
    torch.manual_seed(cfg.seed)
    env = make_env(cfg.env, cfg.num_envs, seed=cfg.seed)
    policy, normalizer = make_actor(cfg, env)
    vf = ValueFunction(int(env.single_observation_space.shape[0]), cfg.vf_hidden)
    sampler = SinglePathSampler(
        env,
        normalizer,
        seed=cfg.seed,
        reward_scale_gamma=cfg.gamma if cfg.normalize_rewards else None,
    )
    algo = TRPO(
        policy,
        cfg.max_kl,
        cfg.cg_iters,
        cfg.cg_damping,
        cfg.fvp_subsample,
        cfg.fvp,
        cfg.backtrack_ratio,
        cfg.max_backtracks,
        cfg.normalize_advantages,
        seed=cfg.seed + 1,
    )
    fitter = ValueFitter(
        vf,
        cfg.vf_fit,
        cfg.vf_max_kl,
        cfg.vf_iters,
        cfg.vf_lr,
        cfg.vf_batch_size,
        seed=cfg.seed + 2,
    )
    return Components(cfg, env, policy, vf, sampler, algo, fitter)


def iteration(c: Components) -> dict[str, float]:
    """One policy iteration of sec. 4.6.1; returns its statistics (without the counters)."""
    cfg = c.config
    t0 = time.perf_counter()
    batch = c.sampler.collect(c.policy, cfg.steps_per_iter)
    t1 = time.perf_counter()
    with torch.no_grad():
        T, N = batch.rewards.shape
        values = c.vf(batch.flat(batch.obs)).view(T, N)  # V_φi, used by the policy step
        next_values = c.vf(batch.flat(batch.next_obs)).view(T, N)
    adv = gae(
        batch.rewards, values, next_values, batch.terminated, batch.truncated, cfg.gamma, cfg.lam
    )  # Eq. (26)
    targets = (adv + values).reshape(-1)  # TD(λ) targets V̂ = V_φi + Â (sec. 4.5, footnote)
    stats = c.algo.update(batch.flat(batch.obs), batch.flat(batch.actions), adv.reshape(-1))
    t2 = time.perf_counter()
    stats.update(c.fitter.fit(batch.flat(batch.obs), targets))  # φ_i+1 after θ_i+1
    t3 = time.perf_counter()
    rets = batch.episode_returns
    stats.update(
        return_mean=float(np.mean(rets)) if rets else math.nan,
        return_std=float(np.std(rets)) if rets else math.nan,
        episode_length_mean=float(np.mean(batch.episode_lengths)) if rets else math.nan,
        episodes=float(len(rets)),
        time_sampling=t1 - t0,
        time_policy=t2 - t1,
        time_value=t3 - t2,
        batch_steps=float(batch.num_steps),
    )
    return stats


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
