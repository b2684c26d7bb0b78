"""Issue 21, item 6: which states bind Eq. (13)'s max-KL constraint on the cart-pole, how its
step compares with the mean-KL step (Eq. 14) on the same batch, and how four readings of
Eq. (13)'s state set learn.

Readings (each a training run of --iters iterations, chapter 3's estimator as Figure 4):
  batch        the max over the batch's states (the default), observations clipped at ±10
  no-clip      the same without observation clipping (obs_clip 1e6)
  subsample    the max over a random 10% of the batch (the Fisher subsample's size)
  raw-obs      no observation normalization at all (the thesis states none)
and the mean-KL TRPO reference on each reading's first batch.

Per iteration, on the batch the max-KL step is taken on: the mean and max KL of the max-KL step
and of the mean-KL step (computed on a copy of the policy), the number of states carrying 99% of
the dual weight (the binding states), and the largest |normalized observation| among them.

    python benchmarks/max_kl_states.py --iters 15 --json benchmarks/max_kl_states.json
"""

from __future__ import annotations

import argparse
import copy
import json

import numpy as np
import torch

import optexp.algos.problem as problem_mod
from optexp.algos.problem import PolicyGradientProblem
from optexp.algos.steps import TrustRegionRule
from optexp.config import make_config
from optexp.run.trainer import build

CH3 = {"advantage": "returns", "baseline": "none", "normalize_advantages": False}
READINGS = {
    "batch": {},
    "no-clip": {"obs_clip": 1e6},
    "subsample": {},
    "raw-obs": {"normalize_obs": False},
}


def run(reading: str, iters: int, seed: int) -> list[dict[str, float]]:
    cfg = make_config({
        "env": "cartpole", "algo": "trpo", "kl": "max", "steps_per_iter": 5000, "num_envs": 5,
        "iters": iters, "seed": seed, "progress": False, "torch_threads": 1, **CH3,
        **READINGS[reading],
    })  # fmt: skip
    c = build(cfg)
    algo = c.algo
    rule = TrustRegionRule(max_kl=cfg.max_kl, cg_iters=cfg.cg_iters)
    gen = torch.Generator().manual_seed(seed)
    real = problem_mod.per_state_kl_matrices
    rows = []
    for it in range(iters):
        sample = algo.source.collect(algo.policy)
        b = sample.batch
        kw = {
            "batch": b,
            "fisher": "analytic",
            "damping": cfg.cg_damping,
            "fvp_subsample": cfg.fvp_subsample,
            "normalize_scores": False,
            "generator": gen,
        }
        ref = copy.deepcopy(algo.policy)  # the mean-KL step on the same batch, on a copy
        mean_stats = rule.step(PolicyGradientProblem(policy=ref, kl="mean", **kw))
        idx = None
        if reading == "subsample":
            idx = torch.randperm(b.size, generator=gen)[: max(1, b.size // 10)]
            problem_mod.per_state_kl_matrices = lambda policy, obs, idx=idx: real(policy, obs[idx])
        try:
            p = PolicyGradientProblem(policy=algo.policy, kl="max", **kw)
            if idx is not None:  # the line search's max KL over the same subset

                def sub_div(dist, p=p, idx=idx):
                    return p.dist_old.kl(dist)[idx].max()

                p.divergence = sub_div  # type: ignore[method-assign]
            p.fisher_product()  # the exact solve: the dual weights over the constraint states
            sol = p.max_kl_solution
            assert sol is not None
            stats = rule.step(p)
        finally:
            problem_mod.per_state_kl_matrices = real
        w = sol.weights.double()
        order = torch.argsort(w, descending=True)
        k = int((torch.cumsum(w[order], 0) < 0.99).sum()) + 1  # states carrying 99% of weight
        states = b.obs if idx is None else b.obs[idx]
        top = states[order[:k]]
        rows.append({
            "iteration": it,
            "return_mean": sample.episodes.return_mean,
            "max_step_kl_mean": stats.kl, "max_step_kl_max": stats.kl_max,
            "mean_step_kl_mean": mean_stats.kl, "mean_step_kl_max": mean_stats.kl_max,
            "binding_states": k, "constraint_states": int(states.shape[0]),
            "binding_obs_absmax": float(top.abs().max()),
            "batch_obs_absmax": float(b.obs.abs().max()),
            "binding_clipped": int((top.abs() >= cfg.obs_clip - 1e-6).any(1).sum()),
        })  # fmt: skip
    c.env.close()
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--iters", type=int, default=15)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    out = {}
    for reading in READINGS:
        rows = run(reading, args.iters, args.seed)
        out[reading] = rows
        r0, rl = rows[0], rows[-1]
        ratio = np.median([r["max_step_kl_mean"] / r["mean_step_kl_mean"] for r in rows])
        print(
            f"{reading:10s} return {r0['return_mean']:.0f} -> {rl['return_mean']:.0f}; median "
            f"mean-KL of the max-KL step / of the mean-KL step {ratio:.3f}; binding states "
            f"{np.median([r['binding_states'] for r in rows]):.0f} of "
            f"{r0['constraint_states']}; |obs| of binding states {rl['binding_obs_absmax']:.2f} "
            f"(batch max {rl['batch_obs_absmax']:.2f}, clipped {rl['binding_clipped']})",
            flush=True,
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"iters": args.iters, "seed": args.seed, "readings": out}, f, indent=1)


if __name__ == "__main__":
    main()
