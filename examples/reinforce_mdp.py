"""REINFORCE on an MDP (sec. 5.10.2, Eq. 44, Figure 14 left) as a stochastic computation graph.

A random tabular MDP (6 states, 3 actions, horizon 8) is written as an explicit graph::

    s_0 ~ p(s_0)                       stochastic, no parameter
    o_t = onehot(s_t)                  deterministic (non-differentiable, but blocked by s_t)
    a_t ~ π_θ(· | o_t)                 score-function node, θ = an optexp CategoricalPolicy
    c_t = −r(s_t, a_t)                 cost
    s_{t+1} ~ P(· | s_t, a_t)          likelihood=False: a numpy simulator, no density needed

Checks, all on the same batch: (1) the SCG gradient equals the policy gradient that optexp's RL
code computes (``optexp.algos.trpo.surrogate_loss`` with reward-to-go advantages from
``optexp.core.advantages.discounted_returns``, γ = 1); (2) its mean over batches matches the exact
policy gradient (dynamic programming, autograd) within 4 standard errors; (3) training with a
learned state baseline b_t(s_t) (Theorem 2) approaches the optimal return found by value
iteration. Run ``python examples/reinforce_mdp.py``; writes ``examples/out/reinforce_mdp.png``.
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np
import torch
from torch import Tensor, nn
from torch.distributions import Categorical

from optexp import scg
from optexp.algos.trpo import surrogate_loss
from optexp.core.advantages import discounted_returns
from optexp.models.policies import CategoricalPolicy

HERE = os.path.dirname(os.path.abspath(__file__))
S, A, T = 6, 3, 8


def make_mdp(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    P = rng.dirichlet(np.ones(S) * 0.5, size=(S, A))  # [S, A, S']
    R = rng.normal(size=(S, A))
    p0 = np.ones(S) / S
    return P, R, p0


def build_graph(
    policy: CategoricalPolicy,
    mdp: tuple[np.ndarray, np.ndarray, np.ndarray],
    seed: int,
    baseline: nn.Module | None = None,
) -> scg.Graph:
    P, R, p0 = mdp
    rng = np.random.default_rng(seed)
    Rt = torch.tensor(R, dtype=torch.float32)
    cum = np.cumsum(P, axis=-1)

    def step(s: Tensor, a: Tensor) -> Tensor:  # the simulator: samples only, no likelihood
        u = rng.random(s.shape[0])[:, None]
        nxt = (u > cum[s.numpy(), a.numpy()]).sum(-1)
        return torch.from_numpy(np.minimum(nxt, S - 1))

    g = scg.Graph()
    s = g.stochastic("s0", lambda: Categorical(probs=torch.tensor(p0, dtype=torch.float32)))
    for t in range(T):
        o = g.deterministic(
            f"o{t}", lambda s: nn.functional.one_hot(s, S).float(), s, differentiable=False
        )
        base = scg.LearnedBaseline(_TimeBaseline(baseline, t), o) if baseline else None
        a = g.stochastic(
            f"a{t}", lambda o: Categorical(logits=policy.logits_net(o)), o, baseline=base
        )
        g.cost(f"c{t}", lambda s, a: -Rt[s, a], s, a)  # Eq. (44): rewards are negative costs
        if t < T - 1:
            s = g.stochastic(f"s{t + 1}", step, s, a, likelihood=False)
    return g


class _TimeBaseline(nn.Module):
    """b_t(s_t): one shared network of (onehot(s_t), t)."""

    def __init__(self, net: nn.Module, t: int) -> None:
        super().__init__()
        self.net, self.t = net, t

    def forward(self, o: Tensor) -> Tensor:
        tf = torch.full((o.shape[0], 1), self.t / T)
        return self.net(torch.cat([o, tf], -1))[:, 0]


def rl_gradient(policy: CategoricalPolicy, s: scg.Sample) -> list[Tensor]:
    """The policy gradient of optexp's RL code on the same batch (ascent direction of reward)."""
    obs = torch.stack([s.values[f"o{t}"] for t in range(T)])  # [T, N, S]
    acts = torch.stack([s.values[f"a{t}"] for t in range(T)])  # [T, N]
    rew = -torch.stack([s.cost_values[f"c{t}"] for t in range(T)]).detach().double()
    N = acts.shape[1]
    zeros = torch.zeros(T, N, dtype=torch.bool)
    ret = discounted_returns(rew, torch.zeros(T, N, dtype=torch.float64), zeros, zeros, 1.0)
    dist = policy(obs.reshape(T * N, S))
    old = dist.log_prob(acts.reshape(-1)).detach()
    L = surrogate_loss(dist, old, acts.reshape(-1), ret.reshape(-1).float())  # Eq. (35), mean
    return list(torch.autograd.grad(L, list(policy.parameters())))


def exact_return(
    policy: CategoricalPolicy, mdp: tuple[np.ndarray, np.ndarray, np.ndarray]
) -> Tensor:
    """J(θ) = E[Σ_t r_t] by forward dynamic programming over state distributions."""
    P, R, p0 = (torch.tensor(v, dtype=torch.float32) for v in mdp)
    pi = torch.softmax(policy.logits_net(torch.eye(S)), -1)  # [S, A]
    d, J = p0, torch.zeros(())
    for _ in range(T):
        J = J + (d[:, None] * pi * R).sum()
        d = torch.einsum("s,sa,sak->k", d, pi, P)
    return J


def optimal_return(mdp: tuple[np.ndarray, np.ndarray, np.ndarray]) -> float:
    """Finite-horizon value iteration (time-dependent optimum; an upper bound for π(a|s))."""
    P, R, p0 = mdp
    V = np.zeros(S)
    for _ in range(T):
        V = (R + P @ V).max(-1)
    return float(p0 @ V)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--iterations", type=int, default=300)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=os.path.join(HERE, "out"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    os.makedirs(args.out, exist_ok=True)
    mdp = make_mdp()
    torch.manual_seed(0)
    policy = CategoricalPolicy(obs_dim=S, n=A, hidden=(32,))
    params = list(policy.parameters())
    res: dict[str, object] = {}

    # (1) SCG gradient == optexp RL policy gradient on the same batch.
    g = build_graph(policy, mdp, seed=0)
    s = g.sample(n=512, seed=0)
    scg_grad = torch.autograd.grad(s.surrogate(), params)
    rl = rl_gradient(policy, s)
    # SCG minimizes the mean over trajectories of Σ_t cost; the RL loss maximizes the mean over
    # all T·N steps of π/π_old · Â: ∇(SCG) = −T ∇(RL).
    diff = max(float((a + T * b).abs().max()) for a, b in zip(scg_grad, rl, strict=True))
    scale = max(float(a.abs().max()) for a in scg_grad)
    res["max_abs_diff_scg_vs_rl"] = diff
    res["max_abs_grad"] = scale
    print(
        f"(1) SCG vs optexp policy gradient, same batch: max |diff| {diff:.2e}"
        f" (max |g| {scale:.3f})"
    )

    # (2) mean over 100 batches vs the exact gradient.
    Jx = exact_return(policy, mdp)
    exact = torch.autograd.grad(-Jx, params)
    batches = []
    for b in range(100):
        gb = build_graph(policy, mdp, seed=100 + b)
        grads = torch.autograd.grad(gb.sample(n=500, seed=100 + b).surrogate(), params)
        batches.append(torch.cat([x.reshape(-1) for x in grads]))
    st = scg.estimator_stats(torch.stack(batches))
    ex = torch.cat([x.reshape(-1) for x in exact])
    z = ((st.mean - ex) / st.stderr.clamp_min(1e-12)).abs()
    mask = st.stderr > 1e-9
    res["max_abs_z"] = float(z[mask].max())
    res["n_params_checked"] = int(mask.sum())
    res["frac_within_4_se"] = float((z[mask] < 4).float().mean())
    # Power of the check: a gradient 10% too small is rejected.
    z_wrong = ((st.mean - 0.9 * ex) / st.stderr.clamp_min(1e-12)).abs()
    res["max_abs_z_vs_0.9_exact"] = float(z_wrong[mask].max())
    print(
        f"(2) 100 batches x 500 trajectories vs exact DP gradient: max |z| {res['max_abs_z']:.2f}"
        f" over {res['n_params_checked']} parameters,"
        f" {100 * res['frac_within_4_se']:.1f}% within 4 SE;"
        f" against 0.9 x exact: max |z| {res['max_abs_z_vs_0.9_exact']:.1f}"
    )

    # (3) training, with and without a learned baseline b_t(s_t).
    curves = {}
    for use_b in (False, True):
        torch.manual_seed(0)
        pol = CategoricalPolicy(obs_dim=S, n=A, hidden=(32,))
        bnet = nn.Sequential(nn.Linear(S + 1, 32), nn.Tanh(), nn.Linear(32, 1)) if use_b else None
        ps = list(pol.parameters()) + (list(bnet.parameters()) if bnet else [])
        opt = torch.optim.Adam(ps, lr=3e-3)
        gtr = build_graph(pol, mdp, seed=1, baseline=bnet)
        curve = []
        for it in range(args.iterations):
            smp = gtr.sample(n=64, seed=10_000 + it)
            opt.zero_grad()
            smp.surrogate().backward()
            opt.step()
            if it % 10 == 0 or it == args.iterations - 1:
                with torch.no_grad():
                    curve.append((it, float(exact_return(pol, mdp))))
        key = "baseline" if use_b else "no_baseline"
        curves[key] = curve
        print(f"(3) {key}: exact return after {args.iterations} iterations {curve[-1][1]:.3f}")
    res["curves"] = curves
    res["initial_return"] = float(Jx.detach())
    res["optimal_return"] = optimal_return(mdp)
    print(
        f"    initial {float(Jx.detach()):.3f},"
        f" optimal (time-dependent policy) {res['optimal_return']:.3f}"
    )
    with open(os.path.join(args.out, "reinforce_mdp.json"), "w") as f:
        json.dump(res, f, indent=1)
    plot(res, os.path.join(args.out, "reinforce_mdp.png"))


def plot(res: dict[str, object], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=80)
    curves = res["curves"]
    assert isinstance(curves, dict)
    for key, curve in curves.items():
        it, j = zip(*curve, strict=True)
        ax.plot(it, j, label=f"REINFORCE as SCG, {key.replace('_', ' ')}")
    ax.axhline(float(res["optimal_return"]), color="k", ls=":", label="optimum (value iteration)")
    ax.set_xlabel("iteration (64 trajectories each)")
    ax.set_ylabel("exact expected return")
    ax.set_title("Eq. (44): tabular MDP, 6 states, 3 actions, T = 8")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


if __name__ == "__main__":
    main()
