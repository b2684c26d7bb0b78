"""Bias and variance of Hessian estimates: plain DiCE vs Loaded DiCE on a small MDP.

The random tabular MDP of ``examples/reinforce_mdp.py`` (6 states, 3 actions, horizon 8), a
tabular softmax policy θ ∈ R^{6×3}, costs ``c_t = −r(s_t, a_t)``. The exact objective
``J(θ) = E[Σ_t c_t]`` comes from forward dynamic programming, so its exact Hessian does too. Each
estimator gives one Hessian-vector product per batch of trajectories (4 fixed random directions);
over many batches we report the per-element variance of a batch HVP and its bias in standard
errors. Baseline ``b_t(s_t)``: the exact cost-to-go ``V_t(s_t)`` of the current policy.

Run: ``PYTHONPATH=src python benchmarks/scg/loaded_dice_mdp.py`` (1 thread, about a minute).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "..", "examples"))

from reinforce_mdp import A, S, T, make_mdp  # noqa: E402

from optexp import scg  # noqa: E402

D = torch.float64


def exact_cost(theta: torch.Tensor, P: torch.Tensor, R: torch.Tensor, p0: torch.Tensor):  # type: ignore[no-untyped-def]
    """``E[Σ_t c_t]`` and the cost-to-go ``V_t(s)`` ``[T, S]`` by dynamic programming."""
    pi = torch.softmax(theta, -1)
    d, J = p0, torch.zeros((), dtype=D)
    for _ in range(T):
        J = J - (d[:, None] * pi * R).sum()
        d = torch.einsum("s,sa,sak->k", d, pi, P)
    V = torch.zeros(T + 1, S, dtype=D)
    for t in range(T - 1, -1, -1):
        V[t] = (pi * (-R + P @ V[t + 1])).sum(-1)
    return J, V[:T]


def rollouts(theta, P, R, p0, n, gen):  # type: ignore[no-untyped-def]
    """``n`` trajectories: log π ``[T, n]`` (differentiable), costs and states ``[T, n]``."""
    logp = torch.log_softmax(theta, -1)
    s = torch.multinomial(p0, n, replacement=True, generator=gen)
    lps, costs, states = [], [], []
    for _ in range(T):
        a = torch.multinomial(logp[s].detach().exp(), 1, generator=gen)[:, 0]
        lps.append(logp[s, a])
        costs.append(-R[s, a])
        states.append(s)
        s = torch.multinomial(P[s, a], 1, generator=gen)[:, 0]
    return torch.stack(lps), torch.stack(costs), torch.stack(states)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--batches", type=int, default=400)
    ap.add_argument("--n", type=int, default=128, help="trajectories per batch")
    ap.add_argument("--out", default=os.path.join(HERE, "loaded_dice_mdp.json"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    P, R, p0 = (torch.tensor(v, dtype=D) for v in make_mdp())
    gen = torch.Generator().manual_seed(0)
    theta0 = torch.randn(S, A, generator=gen, dtype=D)
    vs = torch.randn(4, S, A, generator=gen, dtype=D)
    vs = vs / vs.flatten(1).norm(dim=1)[:, None, None]
    H = torch.autograd.functional.hessian(lambda t: exact_cost(t, P, R, p0)[0], theta0)
    exact = torch.stack([(H.reshape(S * A, S * A) @ v.reshape(-1)) for v in vs])  # [4, 18]
    _, V = exact_cost(theta0, P, R, p0)

    def plain(lp, c, st):  # type: ignore[no-untyped-def]
        return (scg.magic_box(lp.cumsum(0)) * c).sum(0).mean()  # DiCE, sec. 5.3.3

    estimators = {"DiCE (no baseline)": plain}
    for lam in (1.0, 0.9, 0.75, 0.5, 0.0):
        estimators[f"Loaded DiCE λ={lam}"] = lambda lp, c, st, lam=lam: scg.loaded_dice(
            lp, c, lam=lam, baselines=V.gather(1, st)
        )
    hvps: dict[str, list[torch.Tensor]] = {k: [] for k in estimators}
    t0 = time.perf_counter()
    for _ in range(args.batches):
        th = theta0.clone().requires_grad_(True)
        lp, c, st = rollouts(th, P, R, p0, args.n, gen)
        for name, est in estimators.items():  # same trajectories for every estimator
            (g,) = torch.autograd.grad(est(lp, c, st), th, create_graph=True)
            rows = [
                torch.autograd.grad((g * v).sum(), th, retain_graph=True)[0].reshape(-1) for v in vs
            ]
            hvps[name].append(torch.stack(rows))
    res = {}
    ref_var = None
    for name, rows in hvps.items():
        h = torch.stack(rows)  # [batches, 4, 18]
        st = scg.estimator_stats(h)
        var = float(st.var.mean())
        ref_var = var if ref_var is None else ref_var
        z = ((st.mean - exact) / st.stderr).abs()
        bias = float((st.mean - exact).norm() / exact.norm())
        mse = float(((h - exact) ** 2).sum((1, 2)).mean())
        res[name] = {"variance": var, "var_ratio": var / ref_var, "max_abs_z": float(z.max()),
                     "relative_bias": bias, "mse_per_batch": mse}  # fmt: skip
        print(
            f"{name:24s} var {var:10.4g} (×{var / ref_var:7.4f})  rel. bias {bias:6.3f}"
            f"  max|z| {float(z.max()):6.1f}  MSE {mse:9.4g}"
        )
    print(f"{args.batches} batches of {args.n} trajectories, {time.perf_counter() - t0:.1f} s")
    with open(args.out, "w") as f:
        json.dump({"batches": args.batches, "n": args.n, "results": res}, f, indent=1)


if __name__ == "__main__":
    main()
