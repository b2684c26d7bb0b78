"""Evaluate a trained policy: stochastic and deterministic (mean-action) returns."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from optexp.config import ConfigError, make_config
from optexp.envs.make import make_env
from optexp.run.checkpoint import load_checkpoint
from optexp.run.trainer import make_actor


def evaluate(
    run_dir: str | Path,
    episodes: int = 10,
    modes: tuple[str, ...] = ("stochastic", "deterministic"),
    seed: int | None = None,
) -> dict[str, dict[str, float]]:
    """Run ``episodes`` full episodes per mode with the run's last checkpoint.

    Published numbers mix the two modes (ANCHORS.md: SB3's Hopper gives 2400 deterministic and
    1110 stochastic for the same policy), so both are reported by default.

    Returns:
        ``{mode: {"return_mean", "return_std", "length_mean", "episodes"}}`` (undiscounted,
        raw environment rewards).
    """
    run_dir = Path(run_dir)
    ckpt = run_dir / "checkpoints" / "latest.pt"
    if not ckpt.is_file():
        raise ConfigError(f"no checkpoint in {str(run_dir)!r} (expected {ckpt})")
    if episodes < 1:
        raise ConfigError(f"episodes must be a positive integer, got {episodes}")
    cfg = make_config(json.loads((run_dir / "config.json").read_text()))
    state = load_checkpoint(ckpt)["components"]
    seed = cfg.seed + 1_000_003 if seed is None else seed
    probe = make_env(cfg.env, 1, seed=seed)
    policy, norm = make_actor(cfg, probe)
    probe.close()
    policy.load_state_dict(state["policy"])
    norm.load_state_dict(state["sampler"]["normalizer"])  # frozen: evaluation does not update it
    gen = torch.Generator().manual_seed(seed)
    out: dict[str, dict[str, float]] = {}
    for mode in modes:
        returns, lengths = [], []
        remaining = episodes
        round_seed = seed
        while remaining > 0:
            n = min(remaining, 16)
            env = make_env(cfg.env, n)
            obs = env.reset(seed=round_seed)
            round_seed += n
            ret, length = np.zeros(n), np.zeros(n, dtype=np.int64)
            active = np.ones(n, dtype=bool)
            with torch.inference_mode():
                while active.any():
                    dist = policy(torch.from_numpy(norm(obs)))
                    a = dist.mode() if mode == "deterministic" else dist.sample(gen)
                    res = env.step(a.numpy())
                    ret += res.rewards * active
                    length += active
                    active &= ~(res.terminated | res.truncated)
                    obs = res.obs
            env.close()
            returns += ret.tolist()
            lengths += length.tolist()
            remaining -= n
        out[mode] = {
            "return_mean": float(np.mean(returns)),
            "return_std": float(np.std(returns)),
            "length_mean": float(np.mean(lengths)),
            "episodes": float(len(returns)),
        }
    (run_dir / "eval.json").write_text(json.dumps(out, indent=2))
    return out
