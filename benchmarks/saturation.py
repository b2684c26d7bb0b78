"""How saturated a policy's first tanh layer is on its own states (issue #24).

For each run folder, the last checkpoint's mean action is run for ``--steps`` steps (one
environment, resets as they come), and on the states visited the first layer's pre-activations
``W z + b`` (z the observation normalized by the checkpoint's acting statistics) are summarized:
their mean |·|, 95th percentile, the share beyond ±2 (where tanh' < 0.07) and the layer's norms.
``obs_norm_preserve`` keeps the policy a fixed function of the raw observation while the
statistics move; where the states spread as a task is learned that scales the first layer up.

    python benchmarks/saturation.py benchmarks/out/Hopper-v5/optexp-t2-s0/run \\
        benchmarks/out/Hopper-v5/optexp-t6-s0/run
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from optexp.agent import ActingNetwork, load_run
from optexp.envs.make import make_env
from optexp.models.actor import actor_from_config
from optexp.models.reparam import input_layer
from optexp.run.checkpoint import list_checkpoints, read_checkpoint


def saturation(run: Path, steps: int, seed: int) -> str:
    """One table row for ``run``'s last checkpoint."""
    cfg, _ = load_run(run, "load")
    probe = make_env(cfg.env, 1, seed=cfg.seed)
    cps = list_checkpoints(run)
    if not cps:
        raise SystemExit(f"{run}: no checkpoints")
    st = read_checkpoint(cps[0])["components"]  # newest first
    pol, norm = actor_from_config(cfg, probe)
    pol.load_state_dict(st["policy"])
    norm.load_state_dict(st["sampler"]["normalizer"])
    lay = input_layer(pol)
    if lay is None:
        raise SystemExit(f"{run}: the policy has no mlp input layer")
    net = ActingNetwork(policy=pol, normalizer=norm, action_space=probe.single_action_space)
    env = make_env(cfg.env, 1, seed=seed)
    try:
        obs, seen = env.reset(seed=seed), []
        for _ in range(steps):
            seen.append(obs[0].copy())
            with torch.inference_mode():
                obs = env.step(net(torch.from_numpy(obs)).numpy()).obs
    finally:
        env.close()
    with torch.inference_mode():
        pre = lay(net.normalized(torch.from_numpy(np.array(seen))).float()).abs()
        w = lay.weight
    return (
        f"| {run} | {cps[0].stem} | {pre.mean():.2f} | {pre.quantile(0.95):.2f} | "
        f"{(pre > 2).float().mean():.3f} | {w.norm():.1f} | {w.norm(dim=0).max():.2f} |"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--seed", type=int, default=5)
    args = ap.parse_args()
    print(
        "| run | checkpoint | mean abs pre-activation | 95th percentile | share beyond 2 "
        "| weight norm | largest column norm |"
    )
    print("|---|---|---|---|---|---|---|")
    for run in args.runs:
        print(saturation(run, args.steps, args.seed))


if __name__ == "__main__":
    main()
