"""Vine vs single path at an equal number of Q̂ estimates (thesis sec. 3.5.2).

For each task: seconds per iteration (sampling and policy update separately) and simulator steps
per iteration for ``--q`` Q̂ values — single path: q environment steps (one Q̂ per step); vine:
q/K rollout-set states × K branches of H steps plus the trunk — and, on the cart-pole, the
variance of the resulting policy-gradient estimate over independent batches (trace of the
covariance / ‖mean‖²; the same fixed policy, no value function, so only the estimator differs).

    python benchmarks/vine_vs_single_path.py --json benchmarks/vine_vs_single_path.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

import optexp
from optexp.algos.problem import PolicyGradientProblem
from optexp.core.advantages import discounted_returns
from optexp.core.networks import flat_grad, trainable
from optexp.core.normalization import Identity
from optexp.envs.make import make_env
from optexp.models.policies import GaussianPolicy
from optexp.sampling.single_path import SinglePathSampler
from optexp.sampling.vine import VineSampler


def timing(env: str, q: int, H: int, trunk_envs: int, trunk_len: int, iters: int) -> dict:
    out = {}
    common = {"env": env, "iters": iters, "progress": False, "torch_threads": 1}
    for name, kw in (
        ("single_path", {"steps_per_iter": q, "num_envs": 4}),
        (
            "vine",
            {
                "sampling": "vine", "num_envs": trunk_envs, "steps_per_iter": trunk_envs,
                "vine_trunk_len": trunk_len, "vine_q_values": q, "vine_rollout_len": H,
            },
        ),
    ):  # fmt: skip
        res = optexp.train(out=f"/tmp/vine-bench-{env}-{name}-{time.time_ns()}", **common, **kw)
        rows = res.rows[1:]  # the first iteration includes start-up
        out[name] = {
            "time_sampling": statistics.median(r["time_sampling"] for r in rows),
            "time_policy": statistics.median(r["time_policy"] for r in rows),
            "time_value": statistics.median(r["time_value"] for r in rows),
            "env_steps_per_iter": res.rows[-1]["env_steps"] / len(res.rows),
        }
    tot = lambda d: d["time_sampling"] + d["time_policy"] + d["time_value"]
    out["time_ratio_vine_over_single_path"] = tot(out["vine"]) / tot(out["single_path"])
    return out


def gradient_variance(q: int, reps: int) -> dict:
    torch.manual_seed(0)
    pol = GaussianPolicy(obs_dim=4, act_dim=1, hidden=(), log_std=0.5)
    with torch.no_grad():
        pol.mean_net[0].weight.copy_(torch.tensor([[0.5, 1.0, 3.0, 1.0]]))
    gamma, K = 0.99, 4

    def sp(seed: int) -> torch.Tensor:
        s = SinglePathSampler(
            env=make_env("cartpole", 4, seed=seed), normalizer=Identity(), seed=seed
        )
        for _ in range(3):  # leave the reset distribution
            s.collect(pol, 400)
        b = s.collect(pol, q)
        R = discounted_returns(b.rewards, torch.zeros_like(b.rewards), b.terminated,
                               b.truncated, gamma)  # fmt: skip
        R = R - R.mean()
        logp = pol(b.flat(b.obs)).log_prob(b.flat(b.actions))
        return flat_grad((logp * R.reshape(-1)).mean(), trainable(pol))

    def vine(seed: int) -> torch.Tensor:
        v = VineSampler(
            env=make_env("cartpole", 4, seed=seed), branch_env=make_env("cartpole", 32, seed=seed),
            normalizer=Identity(), n_states=q // K, actions_per_state=K, rollout_len=100,
            trunk_len=300, gamma=gamma, seed=seed,
        )  # fmt: skip
        b = v.collect(pol).batch
        return PolicyGradientProblem(policy=pol, batch=b, normalize_scores=False).gradient()

    out = {}
    for name, f in (("single_path", sp), ("vine", vine)):
        G = torch.stack([f(1000 + i) for i in range(reps)])
        m = G.mean(0)
        out[name] = float(G.var(0).sum() / m.pow(2).sum())
    out["variance_ratio_vine_over_single_path"] = out["vine"] / out["single_path"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--q", type=int, default=500, help="Q̂ values per iteration")
    ap.add_argument("--iters", type=int, default=4)
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    torch.set_num_threads(1)
    res = {
        "cartpole": timing("ContinuousCartPole-v0", a.q, 50, 16, 1000, a.iters),
        "hopper": timing("ThesisHopper-v0", a.q, 100, 16, 1000, a.iters),
        "cartpole_gradient_variance": gradient_variance(a.q, a.reps),
    }
    print(json.dumps(res, indent=2))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
