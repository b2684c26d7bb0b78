"""Why a policy at InvertedPendulum-v5's maximum falls (issue #24): the observation normalizer.

For each checkpoint of a run (train it with ``--keep-checkpoints 1000``), the sampled policy is
run for ``--episodes`` episodes twice: with the checkpoint's own observation statistics and with
those of a reference checkpoint (``--ref``, early at the maximum). A fall is an episode that ends
before the 1,000-step limit. Falls with the own statistics and none with the reference ones
mean that the statistics, not the parameters, moved the policy off the maximum.

    optexp train --env InvertedPendulum-v5 --steps-per-iter 5000 --num-envs 8 --iters 60 \\
        --seed 1 --keep-checkpoints 1000 --out runs/ip-s1
    python benchmarks/cap_drift.py runs/ip-s1 --ref 14 --episodes 64

``--mode mean`` runs the mean action instead; without ``--ref`` only the own statistics are run
(with ``obs_norm_preserve`` the parameters belong to their own statistics, so another
checkpoint's are no reference). Episode ``i`` of a cell starts from reset seed ``7 + it + i``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from optexp.agent import ActingNetwork, load_run
from optexp.envs.make import make_env
from optexp.models.actor import actor_from_config
from optexp.run.checkpoint import list_checkpoints, read_checkpoint
from optexp.sampling.rollout import run_episodes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--ref", type=int, default=None, help="the reference checkpoint's iteration")
    ap.add_argument("--mode", choices=("sampled", "mean"), default="sampled")
    ap.add_argument("--start", type=int, default=None, help="first iteration (default --ref)")
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--every", type=int, default=2, help="every k-th checkpoint from --ref on")
    args = ap.parse_args()
    cfg, _ = load_run(args.run, "load")
    probe = make_env(cfg.env, 1, seed=cfg.seed)
    cps = {int(p.stem.split("-")[1]): p for p in list_checkpoints(args.run)}
    if args.ref is not None and args.ref not in cps:
        raise SystemExit(f"no checkpoint iter-{args.ref:06d}.pt in {args.run}")
    start = args.start if args.start is not None else (args.ref or 0)

    def nets(it: int):
        st = read_checkpoint(cps[it])["components"]
        pol, norm = actor_from_config(cfg, probe)
        pol.load_state_dict(st["policy"])
        norm.load_state_dict(st["sampler"]["normalizer"])
        return pol, norm

    def falls(pol, norm, seed: int) -> int:
        net = ActingNetwork(policy=pol, normalizer=norm, action_space=probe.single_action_space)
        gen = torch.Generator().manual_seed(seed)
        env = make_env(cfg.env, args.episodes, backend=cfg.vec_env)
        try:
            with torch.inference_mode():
                done = run_episodes(
                    env,
                    env.reset(seed=seed),
                    lambda t, o: (
                        net(torch.from_numpy(o))
                        if args.mode == "mean"
                        else net.bound(net.policy(net.normalized(torch.from_numpy(o))).sample(gen))
                    ).numpy(),
                    score=True,
                )
        finally:
            env.close()
        return int((done.lengths < 1000).sum())

    ref_norm = None if args.ref is None else nets(args.ref)[1]
    print(
        f"{args.run}: {args.mode} action, {args.episodes} episodes per cell, reference {args.ref}"
    )
    print("| iteration | falls, own statistics | falls, reference statistics | obs std (own) |")
    print("|---|---|---|---|")
    tot = [0, 0]
    its = [i for i in sorted(cps) if i >= start and (i - start) % args.every == 0]
    for it in its:
        pol, norm = nets(it)
        own = falls(pol, norm, 7 + it)
        ref = "–" if ref_norm is None else falls(pol, ref_norm, 7 + it)
        tot[0] += own
        tot[1] += 0 if isinstance(ref, str) else ref
        sd = np.round(1.0 / norm.stats()[1], 3).tolist()
        print(f"| {it} | {own} | {ref} | {sd} |", flush=True)
    n = len(its) * args.episodes
    print(f"| all | {tot[0]}/{n} | {'–' if ref_norm is None else tot[1]}/{n} | |")


if __name__ == "__main__":
    main()
