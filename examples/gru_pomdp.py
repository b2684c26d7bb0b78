"""A GRU policy on a POMDP (thesis sec. 5.10.2, Eq. 45, Figure 14 right), with the tracer.

Cart-pole with the velocities hidden (``optexp.envs.cartpole.ContinuousCartPole`` with
``hide_velocities=True``: the agent sees only the cart position and the pole angle), so the policy
must infer velocities from the observation history. The policy is a GRU over ``o_1 … o_t`` with a
Gaussian force ``a_t ~ N(μ(h_t), σ)``; the baseline ``b_t(o_1 … o_t)`` is a learned function of the
GRU state (which ``a_t`` does not influence) and of ``t`` — exactly Eq. (45).

The simulator is numpy, so the program uses ``scg.trace("time")``: each cost ``−r_t`` counts as
influenced by every action sampled before it, which is the reward-to-go of Eq. (45). The rewards
are +1 per step until the first failure (later steps are masked), horizon 200.

Compared with a feedforward policy that sees only ``o_t`` (same budget). Run
``python examples/gru_pomdp.py --iterations 150``; writes ``examples/out/gru_pomdp.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import torch
from torch import Tensor, nn
from torch.distributions import Normal

from optexp import scg
from optexp.envs.cartpole import ContinuousCartPole

HERE = os.path.dirname(os.path.abspath(__file__))


class RecurrentPolicy(nn.Module):
    """GRU over observations (``recurrent=True``) or a memoryless MLP of ``o_t`` only."""

    def __init__(self, obs_dim: int = 2, hidden: int = 32, recurrent: bool = True) -> None:
        super().__init__()
        self.recurrent = recurrent
        self.hidden = hidden
        self.cell = nn.GRUCell(obs_dim, hidden) if recurrent else None
        self.ff = None if recurrent else nn.Sequential(nn.Linear(obs_dim, hidden), nn.Tanh())
        self.mu = nn.Linear(hidden, 1)
        self.log_std = nn.Parameter(torch.tensor([0.5]))

    def step(self, obs: Tensor, h: Tensor) -> tuple[Normal, Tensor]:
        h = self.cell(obs, h) if self.cell is not None else self.ff(obs)  # type: ignore[misc]
        return Normal(5.0 * self.mu(h)[:, 0], self.log_std.exp()), h


class TimeValue(nn.Module):
    """b_t(o_1..o_t) = MLP([h_t, t / T])."""

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(hidden + 1, 64), nn.Tanh(), nn.Linear(64, 1))

    def forward(self, h: Tensor, tfeat: Tensor) -> Tensor:
        return self.net(torch.cat([h, tfeat], -1))[:, 0]


def rollout(
    policy: RecurrentPolicy, baseline: scg.LearnedBaseline, env: ContinuousCartPole, horizon: int
) -> tuple[scg.Tracer, float]:
    """One batch of episodes as a traced stochastic computation graph; returns (trace, mean len)."""
    n = env.num_envs
    obs = torch.from_numpy(env.reset())
    h = torch.zeros(n, policy.hidden)
    alive = torch.ones(n)
    with scg.trace("time") as t:
        for k in range(horizon):
            dist, h = policy.step(obs, h)
            tfeat = torch.full((n, 1), k / horizon)
            a = scg.sample(f"a{k}", dist, baseline=baseline, baseline_inputs=(h.detach(), tfeat))
            res = env.step(a.detach().numpy())  # the dynamics: numpy, no likelihood (Eq. 45)
            scg.cost(f"c{k}", -alive.clone())  # reward +1 while the first episode lasts
            alive = alive * torch.from_numpy(~res.terminated).float()
            obs = torch.from_numpy(res.obs)
            if alive.sum() == 0:
                break
    return t, float(-t.costs.mean())


def train(recurrent: bool, iterations: int, n: int, horizon: int, seed: int) -> list[tuple]:
    torch.manual_seed(seed)
    policy = RecurrentPolicy(recurrent=recurrent)
    bnet = TimeValue(policy.hidden)
    baseline = scg.LearnedBaseline(bnet, center=False)
    opt = torch.optim.Adam([*policy.parameters(), *bnet.parameters()], lr=3e-3)
    env = ContinuousCartPole(num_envs=n, max_steps=horizon, hide_velocities=True)
    env.reset(seed=seed)
    curve, t0 = [], time.perf_counter()
    for it in range(iterations):
        env.rng = np.random.default_rng(seed * 100_003 + it)
        tr, mean_len = rollout(policy, baseline, env, horizon)
        opt.zero_grad()
        # Eq. (45) surrogate plus the baseline regression; scaled by 1/T to keep Adam steady.
        (tr.surrogate() / horizon).backward()
        opt.step()
        curve.append((it, time.perf_counter() - t0, mean_len))
        if it % 25 == 0:
            print(
                f"  {'GRU' if recurrent else 'MLP'} it {it:4d} mean episode length {mean_len:6.1f}"
            )
    return curve


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--iterations", type=int, default=150)
    ap.add_argument("--envs", type=int, default=64)
    ap.add_argument("--horizon", type=int, default=200)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=os.path.join(HERE, "out"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    os.makedirs(args.out, exist_ok=True)
    res = {}
    for recurrent in (True, False):
        key = "gru" if recurrent else "feedforward"
        res[key] = train(recurrent, args.iterations, args.envs, args.horizon, seed=0)
        last = np.mean([c[2] for c in res[key][-10:]])
        print(f"{key}: mean episode length over the last 10 iterations {last:.1f}")
    with open(os.path.join(args.out, "gru_pomdp.json"), "w") as f:
        json.dump(res, f, indent=1)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=80)
    for key, curve in res.items():
        it, _, ln = zip(*curve, strict=True)
        ax.plot(it, ln, label=f"{key} policy")
    ax.set_xlabel(f"iteration ({args.envs} episodes each)")
    ax.set_ylabel(f"mean episode length (max {args.horizon})")
    ax.set_title("Eq. (45): cart-pole with hidden velocities")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "gru_pomdp.png"))
    plt.close(fig)


if __name__ == "__main__":
    main()
