"""Bias and variance of the GAE policy gradient on the cart-pole over a (γ, λ) grid (docs/pgvar.md).

A fixed noisy linear controller (the thesis's linear policy class) and a 20-unit value network
fitted to its γ = 0.99 returns; then :func:`optexp.experiments.pgvar.measure_pg_bias_variance`.

    PYTHONPATH=src python examples/pgvar_cartpole.py --out runs/pgvar
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from optexp.core.advantages import discounted_returns
from optexp.envs.cartpole import ContinuousCartPole
from optexp.experiments.pgvar import measure_pg_bias_variance, plot_pgvar, sample_episodes
from optexp.models.policies import GaussianPolicy
from optexp.models.values import ValueFitter, ValueFunction


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("runs/pgvar"))
    ap.add_argument("--batches", type=int, default=100)
    ap.add_argument("--reference-batches", type=int, default=1000)
    ap.add_argument("--max-steps", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    policy = GaussianPolicy(obs_dim=4, act_dim=1, hidden=(), log_std=math.log(6.0))
    with torch.no_grad():  # force = K·(x, ẋ, θ, θ̇) + N(0, 6²): balances, fails ~20% of episodes
        policy.mean_net[0].weight.copy_(torch.tensor([[1.0, 2.0, 30.0, 5.0]]))
    env = ContinuousCartPole(
        num_envs=20, max_steps=args.max_steps
    )  # thesis: 20 trajectories per batch
    env.reset(seed=args.seed + 1000)
    gen = torch.Generator().manual_seed(args.seed + 1000)
    obs, targets = [], []
    for _ in range(10):  # fit V to γ = 0.99 returns of 200 episodes
        tr = sample_episodes(env, policy, gen, 10**6)
        ret = discounted_returns(
            tr.rewards, torch.zeros_like(tr.rewards), tr.terminated, tr.truncated, 0.99
        )
        obs.append(tr.obs[tr.alive])
        targets.append(ret[tr.alive].float())
    vf = ValueFunction(4, hidden=(20,))
    ValueFitter(vf, method="adam", iters=30, lr=3e-3, batch_size=256).fit(
        torch.cat(obs), torch.cat(targets)
    )
    t0 = time.perf_counter()
    res = measure_pg_bias_variance(
        policy=policy,
        value_fn=vf,
        env=env,
        gammas=[0.9, 0.95, 0.97, 0.99, 0.995, 1.0],
        lams=[0.0, 0.5, 0.8, 0.9, 0.96, 0.99, 1.0],
        num_batches=args.batches,
        reference_batches=args.reference_batches,
        seed=args.seed,
    )
    seconds = time.perf_counter() - t0
    args.out.mkdir(parents=True, exist_ok=True)
    plot_pgvar(res, args.out / "pgvar.png")
    summary = {
        "seconds": seconds,
        "mean_episode_length": res.mean_episode_length,
        "reference_grad_norm": float(np.linalg.norm(res.reference_grad)),
        "reference_se_norm": float(np.linalg.norm(res.reference_se)),
        "gammas": res.gammas.tolist(),
        "lams": res.lams.tolist(),
        "bias": res.bias.round(3).tolist(),
        "bias_noise": res.bias_noise.round(3).tolist(),
        "variance": res.variance.round(2).tolist(),
        "variance_se": res.variance_se.round(2).tolist(),
    }
    (args.out / "pgvar.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
