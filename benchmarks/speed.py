"""Speed benchmark: sampling, policy update and value fit, each against a reference measured in
the same process.

    python benchmarks/speed.py --env Hopper-v5 --repeats 5 [--sb3] [--json out.json]

Reports (medians over repeats):
  (b) time per iteration split into sampling, policy update and value fit;
  (c) the policy update's cost as a multiple of one plain gradient evaluation of the surrogate
      on the same batch, for several Fisher-vector-product settings;
  (d) the sampling rate, policy inference included, as a fraction of the raw vector-env step
      rate with random actions;
  (e) end-to-end steps per second against Stable-Baselines3-contrib's TRPO at the same batch
      size (with --sb3).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch

from optexp.algos.problem import PolicyGradientProblem, surrogate_loss
from optexp.algos.steps import TrustRegionRule
from optexp.config import make_config
from optexp.core.networks import flat_grad
from optexp.data import UpdateBatch
from optexp.envs import make_env
from optexp.run.build import build
from optexp.run.trainer import iteration


def raw_env_rate(env_id: str, num_envs: int, steps: int, seed: int) -> float:
    """Steps/s of the vector env alone, uniformly random actions, resets included."""
    env = make_env(env_id, num_envs, seed=seed)
    space = env.single_action_space
    rng = np.random.default_rng(seed)
    n = -(-steps // num_envs)
    if hasattr(space, "low"):
        acts = rng.uniform(space.low, space.high, size=(n, num_envs, *space.shape))
    else:
        acts = rng.integers(0, space.n, size=(n, num_envs))
    t0 = time.perf_counter()
    for a in acts:
        env.step(a)
    dt = time.perf_counter() - t0
    env.close()
    return n * num_envs / dt


def update_cost(cfg, batch_obs, batch_act, adv, settings, repeats):
    """Median seconds of one TRPO update per FVP setting, and of one plain gradient."""
    c = build(cfg)
    policy = c.policy
    params = [p for p in policy.parameters()]
    with torch.no_grad():
        logp_old = policy(batch_obs).log_prob(batch_act)
    grad_times = []
    for _ in range(repeats * 3):
        t0 = time.perf_counter()
        flat_grad(surrogate_loss(policy(batch_obs), logp_old, batch_act, adv), params)
        grad_times.append(time.perf_counter() - t0)
    out = {"plain_gradient_s": statistics.median(grad_times)}
    state = {k: v.clone() for k, v in policy.state_dict().items()}
    for name, kw in settings.items():
        times = []
        for _ in range(repeats):
            policy.load_state_dict(state)
            rule = TrustRegionRule(max_kl=cfg.max_kl, cg_iters=kw.get("cg_iters", cfg.cg_iters))
            t0 = time.perf_counter()
            problem = PolicyGradientProblem(
                policy=policy,
                batch=UpdateBatch(obs=batch_obs, actions=batch_act, scores=adv),
                fisher=kw["fisher"],
                damping=cfg.cg_damping,
                fvp_subsample=kw["fvp_subsample"],
                generator=torch.Generator().manual_seed(0),
            )
            rule.step(problem)
            times.append(time.perf_counter() - t0)
        out[name] = statistics.median(times)
    policy.load_state_dict(state)
    return out


def sb3_rate(env_id: str, total: int, n_steps: int, seed: int) -> float:
    """Steps/s of SB3-contrib TRPO (its defaults, 1 env, n_steps as given)."""
    import gymnasium as gym
    from sb3_contrib import TRPO as SB3TRPO

    torch.set_num_threads(1)
    model = SB3TRPO("MlpPolicy", gym.make(env_id), n_steps=n_steps, seed=seed, verbose=0)
    t0 = time.perf_counter()
    model.learn(total_timesteps=total)
    return total / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--env", default="Hopper-v5")
    ap.add_argument("--iters", type=int, default=12, help="training iterations timed (b, e)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--sb3", action="store_true", help="also time SB3-contrib TRPO (e)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--num-envs", type=int, default=0, help="override the preset's num_envs")
    ap.add_argument("--big-batch", type=int, default=50_000, help="batch size for (c')")
    args = ap.parse_args()
    torch.set_num_threads(1)
    extra = {"num_envs": args.num_envs} if args.num_envs else {}
    cfg = make_config({"env": args.env, "progress": False, **extra})
    res: dict[str, object] = {
        "env": args.env,
        "steps_per_iter": cfg.steps_per_iter,
        "num_envs": cfg.num_envs,
    }

    # (d) raw vector env vs our sampler (policy inference included), interleaved
    raw, samp, samp_torch = [], [], []
    c = build(cfg)
    c_torch = build(cfg)
    c_torch.algo.source.sampler.numpy_inference = False  # act through PyTorch, for comparison
    for r in range(args.repeats):
        raw.append(raw_env_rate(args.env, cfg.num_envs, cfg.steps_per_iter, seed=r))
        for comp, out in ((c, samp), (c_torch, samp_torch)):
            t0 = time.perf_counter()
            comp.algo.source.sampler.collect(comp.policy, cfg.steps_per_iter)
            out.append(cfg.steps_per_iter / (time.perf_counter() - t0))
    res["raw_env_steps_per_s"] = statistics.median(raw)
    res["sampler_steps_per_s"] = statistics.median(samp)
    res["sampling_fraction_of_raw"] = statistics.median(
        s / r for s, r in zip(samp, raw, strict=True)
    )
    res["sampling_fraction_of_raw_torch_inference"] = statistics.median(
        s / r for s, r in zip(samp_torch, raw, strict=True)
    )

    # (b) time split over training iterations
    c = build(cfg)
    rows = [iteration(c) for _ in range(args.iters)]
    rows = rows[2:]  # warm-up
    for k in ("time_sampling", "time_policy", "time_value"):
        res[k] = statistics.median(r[k] for r in rows)
    tot = [r["time_sampling"] + r["time_policy"] + r["time_value"] for r in rows]
    res["time_iteration"] = statistics.median(tot)
    res["optexp_steps_per_s"] = statistics.median(cfg.steps_per_iter / t for t in tot)

    # (c) update cost vs one plain gradient on the same batch
    batch = c.algo.source.sampler.collect(c.policy, cfg.steps_per_iter)
    obs, act = batch.flat(batch.obs), batch.flat(batch.actions)
    adv = torch.randn(obs.shape[0], generator=torch.Generator().manual_seed(0))
    settings = {
        "update_analytic_sub0.1_s": {"fisher": "analytic", "fvp_subsample": 0.1, "cg_iters": 10},
        "update_hessian_sub0.1_s": {"fisher": "hessian", "fvp_subsample": 0.1, "cg_iters": 10},
        "update_analytic_sub1.0_s": {"fisher": "analytic", "fvp_subsample": 1.0, "cg_iters": 10},
        "update_hessian_sub1.0_s": {"fisher": "hessian", "fvp_subsample": 1.0, "cg_iters": 10},
    }
    costs = update_cost(cfg, obs, act, adv, settings, args.repeats)
    res.update(costs)
    for k in settings:
        res[k.removesuffix("_s") + "_x_grad"] = costs[k] / costs["plain_gradient_s"]

    # (c') the same at the thesis's batch sizes (sec. 3.14: 50k-1M steps per iteration), on a
    # synthetic batch of the same shapes
    big = args.big_batch
    g = torch.Generator().manual_seed(1)
    obs_b = torch.randn(big, obs.shape[1], generator=g)
    act_b = torch.randn(big, *act.shape[1:], generator=g)
    adv_b = torch.randn(big, generator=g)
    costs_b = update_cost(cfg, obs_b, act_b, adv_b, settings, max(2, args.repeats // 2))
    res["big_batch"] = big
    for k in settings:
        res[k.removesuffix("_s") + f"_x_grad_at_{big}"] = costs_b[k] / costs_b["plain_gradient_s"]

    if args.sb3:
        total = cfg.steps_per_iter * 6
        res["sb3_steps_per_s"] = sb3_rate(args.env, total, cfg.steps_per_iter, 0)
        res["speedup_vs_sb3"] = res["optexp_steps_per_s"] / res["sb3_steps_per_s"]

    width = max(len(k) for k in res)
    for k, v in res.items():
        print(f"{k:<{width}}  {v:.4g}" if isinstance(v, float) else f"{k:<{width}}  {v}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
