"""Speed benchmark (issue #20's goals): every figure a ratio to a reference of the same run.

    python benchmarks/speed.py --env Hopper-v5 --num-envs 16 --repeats 5 --sb3 --json out.json

Reports (medians over interleaved repeats):
  (d) sampling: the TRPO sampler's rate, policy inference included, on ``--vec-env`` (default
      ``auto``: the threaded MuJoCo batch) with ``--num-envs`` environments, and that backend's
      random-action rate, each ÷ the random-action rate of Gymnasium's ``SyncVectorEnv`` × 8
      (goal ≥ 2.4);
  (b) time per training iteration split into sampling, policy update and value fit;
  (c) one TRPO policy update ÷ one plain gradient of the surrogate on the same batch, at the
      iteration's batch and at ``--big-batch`` (goal ≤ 2), for the preset's Fisher settings and
      the thesis's (analytic, 10% of the states, CG 10) and 5% of the states with CG 10;
  (e) with ``--sb3``: end-to-end steps/s ÷ Stable-Baselines3-contrib's TRPO (one environment, its
      default) with the same network (64-64 tanh), batch, CG iterations and damping, value epochs
      and minibatch, KL limit and Fisher subsampling (goal ≥ 10): each optexp iteration is
      followed by one of SB3's, the ratio is the median of the pairs' ratios, and SB3's
      iteration is split into rollout collection and ``train``.

``--parts`` picks the measurements (default ``d,b,c``; ``b`` includes ``e`` with ``--sb3``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from typing import Any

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


def random_rate(env_id: str, num_envs: int, steps: int, seed: int, backend: str) -> float:
    """Steps/s of a vector env alone, uniformly random actions, resets included."""
    env = make_env(env_id, num_envs, seed=seed, backend=backend)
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


def update_cost(cfg, obs, act, adv, settings: dict[str, dict[str, Any]], repeats: int) -> dict:
    """One plain gradient and one TRPO update per setting, interleaved (gradient, update,
    gradient, ...) so that load changes hit both alike: median seconds, the median of the
    per-repeat ratios of wall-clock time, and the same for this thread's CPU time
    (``time.thread_time``; torch runs on one thread here), which time spent preempted by other
    processes does not inflate: on a shared, loaded machine the CPU-time ratio is the cost
    ratio, the wall-clock one is noise around it."""
    policy = build(cfg).policy
    params = list(policy.parameters())
    with torch.no_grad():
        logp_old = policy(obs).log_prob(act)
    state = {k: v.clone() for k, v in policy.state_dict().items()}

    def grad() -> tuple[float, float]:
        t0, c0 = time.perf_counter(), time.thread_time()
        flat_grad(surrogate_loss(policy(obs), logp_old, act, adv), params)
        return time.perf_counter() - t0, time.thread_time() - c0

    def update(kw: dict[str, Any]) -> tuple[float, float]:
        policy.load_state_dict(state)
        rule = TrustRegionRule(max_kl=cfg.max_kl, cg_iters=kw["cg_iters"])
        t0, c0 = time.perf_counter(), time.thread_time()
        problem = PolicyGradientProblem(
            policy=policy,
            batch=UpdateBatch(obs=obs, actions=act, scores=adv),
            fisher=kw["fisher"],
            damping=cfg.cg_damping,
            fvp_subsample=kw["fvp_subsample"],
            generator=torch.Generator().manual_seed(0),
        )
        rule.step(problem)
        return time.perf_counter() - t0, time.thread_time() - c0

    for kw in settings.values():  # warm-up
        grad(), update(kw)
    g_times: list[float] = []
    g_cpu: list[float] = []
    u_times: dict[str, list[float]] = {k: [] for k in settings}
    ratios: dict[str, list[float]] = {k: [] for k in settings}
    cpu_ratios: dict[str, list[float]] = {k: [] for k in settings}
    for _ in range(repeats):
        for name, kw in settings.items():
            g, gc = grad()
            u, uc = update(kw)
            g_times.append(g)
            g_cpu.append(gc)
            u_times[name].append(u)
            ratios[name].append(u / g)
            cpu_ratios[name].append(uc / max(gc, 1e-9))
    policy.load_state_dict(state)
    out: dict[str, float] = {
        "plain_gradient_s": statistics.median(g_times),
        "plain_gradient_cpu_s": statistics.median(g_cpu),
    }
    for name in settings:
        out[f"update_{name}_s"] = statistics.median(u_times[name])
        out[f"update_{name}_x_grad"] = statistics.median(ratios[name])
        out[f"update_{name}_x_grad_cpu"] = statistics.median(cpu_ratios[name])
    return out


class SB3Runner:
    """SB3-contrib TRPO with optexp's settings (one environment, SB3's default), stepped one
    iteration (``n_steps`` transitions and one ``train``) at a time so that its iterations can
    interleave with optexp's; each iteration's seconds in rollout collection and in ``train``
    (policy step and critic epochs) are timed around SB3's own methods."""

    def __init__(self, cfg: Any, seed: int) -> None:
        import gymnasium as gym
        from sb3_contrib import TRPO as SB3TRPO

        self.n = cfg.steps_per_iter
        self.model = SB3TRPO(
            "MlpPolicy",
            gym.make(cfg.env),
            n_steps=cfg.steps_per_iter,
            batch_size=cfg.vf_batch_size,
            gamma=cfg.gamma,
            gae_lambda=cfg.lam,
            cg_max_steps=cfg.cg_iters,
            cg_damping=cfg.cg_damping,
            n_critic_updates=cfg.vf_iters,
            learning_rate=cfg.vf_lr,
            target_kl=cfg.max_kl,
            sub_sampling_factor=max(1, round(1.0 / cfg.fvp_subsample)),
            policy_kwargs={"net_arch": {"pi": list(cfg.policy_hidden), "vf": list(cfg.vf_hidden)}},
            seed=seed,
            verbose=0,
            device="cpu",
        )
        self.spent = {"collect_rollouts": 0.0, "train": 0.0}
        for name in self.spent:
            inner = getattr(self.model, name)

            def timed(*a: Any, _inner: Any = inner, _name: str = name, **k: Any) -> Any:
                t = time.perf_counter()
                out = _inner(*a, **k)
                self.spent[_name] += time.perf_counter() - t
                return out

            setattr(self.model, name, timed)
        self.first = True

    def iteration(self) -> dict[str, float]:
        """One SB3 iteration: its wall, rollout and train seconds."""
        for k in self.spent:
            self.spent[k] = 0.0
        t0 = time.perf_counter()
        self.model.learn(total_timesteps=self.n, reset_num_timesteps=self.first)
        self.first = False
        return {
            "wall": time.perf_counter() - t0,
            "rollout": self.spent["collect_rollouts"],
            "train": self.spent["train"],
        }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--env", default="Hopper-v5")
    ap.add_argument("--iters", type=int, default=12, help="training iterations timed (b, e)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--sb3", action="store_true", help="also time SB3-contrib TRPO (e)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--num-envs", type=int, default=0, help="override the preset's num_envs")
    ap.add_argument("--vec-env", default="auto", help="vector-env backend for optexp")
    ap.add_argument(
        "--set", nargs="*", default=[], metavar="KEY=VALUE", help="more config overrides"
    )
    ap.add_argument("--big-batch", type=int, default=50_000, help="batch size for (c) at scale")
    ap.add_argument("--parts", default="d,b,c", help="measurements to run: d, b (and e), c")
    args = ap.parse_args()
    parts = set(args.parts.split(","))
    torch.set_num_threads(1)
    extra: dict[str, Any] = dict(kv.split("=", 1) for kv in args.set)
    if args.num_envs:
        extra["num_envs"] = args.num_envs
    cfg = make_config({"env": args.env, "progress": False, "vec_env": args.vec_env, **extra})
    probe = make_env(args.env, cfg.num_envs, backend=args.vec_env)
    res: dict[str, object] = {
        "env": args.env,
        "steps_per_iter": cfg.steps_per_iter,
        "num_envs": cfg.num_envs,
        "vec_env": f"{args.vec_env} -> {type(probe).__name__}",
        "fvp_subsample": cfg.fvp_subsample,
        "cg_iters": cfg.cg_iters,
        "cpus": len(os.sched_getaffinity(0)),
        "load_average_1min": os.getloadavg()[0],
    }
    probe.close()

    # (d) SyncVectorEnv x 8, random actions (the reference) / our backend, random actions /
    # our sampler with policy inference, interleaved
    ref, raw, samp = [], [], []
    c = build(cfg)
    steps = max(cfg.steps_per_iter, 4096)
    for r in range(args.repeats if "d" in parts else 0):
        ref.append(random_rate(args.env, 8, steps, seed=r, backend="gymnasium"))
        raw.append(random_rate(args.env, cfg.num_envs, steps, seed=r, backend=args.vec_env))
        t0 = time.perf_counter()
        c.algo.source.sampler.collect(c.policy, steps)
        samp.append(steps / (time.perf_counter() - t0))
    if ref:
        res["sync8_random_steps_per_s"] = statistics.median(ref)
        res["backend_random_steps_per_s"] = statistics.median(raw)
        res["sampler_steps_per_s"] = statistics.median(samp)
        res["backend_random_x_sync8"] = statistics.median(
            a / b for a, b in zip(raw, ref, strict=True)
        )
        res["sampler_x_sync8"] = statistics.median(a / b for a, b in zip(samp, ref, strict=True))

    # (b) time split over training iterations; (e) with --sb3 each one followed by one of
    # SB3-contrib's (same batch), so that load changes hit both alike
    c = build(cfg)
    sb3 = SB3Runner(cfg, 0) if args.sb3 else None
    rows, walls, sb3_rows = [], [], []
    for i in range(args.iters if "b" in parts else 0):
        t0 = time.perf_counter()
        row = iteration(c)
        wall = time.perf_counter() - t0
        theirs = sb3.iteration() if sb3 is not None else None
        if i >= 2:  # 2 warm-up iterations each
            rows.append(row)
            walls.append(wall)
            if theirs is not None:
                sb3_rows.append(theirs)
    for k in ("time_sampling", "time_policy", "time_value") if rows else ():
        res[k] = statistics.median(r[k] for r in rows)
    if rows:
        tot = [r["time_sampling"] + r["time_policy"] + r["time_value"] for r in rows]
        res["time_iteration"] = statistics.median(tot)
        res["time_iteration_wall"] = statistics.median(walls)
        res["optexp_steps_per_s"] = statistics.median(cfg.steps_per_iter / t for t in walls)
    if sb3_rows:
        res["sb3_time_iteration"] = statistics.median(r["wall"] for r in sb3_rows)
        res["sb3_time_rollout"] = statistics.median(r["rollout"] for r in sb3_rows)
        res["sb3_time_train"] = statistics.median(r["train"] for r in sb3_rows)
        res["sb3_steps_per_s"] = statistics.median(cfg.steps_per_iter / r["wall"] for r in sb3_rows)
        res["speedup_vs_sb3"] = statistics.median(
            r["wall"] / w for r, w in zip(sb3_rows, walls, strict=True)
        )

    # (c) update cost vs one plain gradient on the same batch, then at the thesis's scale
    # (sec. 3.14: 50k-1M steps per iteration) on a synthetic batch of the same shapes
    batch = c.algo.source.sampler.collect(c.policy, cfg.steps_per_iter)
    obs, act = batch.flat(batch.obs), batch.flat(batch.actions)
    adv = torch.randn(obs.shape[0], generator=torch.Generator().manual_seed(0))
    settings = {
        "preset": {
            "fisher": cfg.fisher,
            "fvp_subsample": cfg.fvp_subsample,
            "cg_iters": cfg.cg_iters,
        },
        "thesis": {"fisher": "analytic", "fvp_subsample": 0.1, "cg_iters": 10},
        "sub0.05_cg10": {"fisher": "analytic", "fvp_subsample": 0.05, "cg_iters": 10},
    }
    if "c" in parts:
        for k, v in update_cost(cfg, obs, act, adv, settings, 3 * args.repeats).items():
            res[k] = v
        big = args.big_batch
        g = torch.Generator().manual_seed(1)
        obs_b = torch.randn(big, *obs.shape[1:], generator=g)
        act_b = torch.randn(big, *act.shape[1:], generator=g)
        adv_b = torch.randn(big, generator=g)
        res["big_batch"] = big
        for k, v in update_cost(cfg, obs_b, act_b, adv_b, settings, max(3, args.repeats)).items():
            res[f"{k}_at_{big}"] = v

    res["load_average_1min_end"] = os.getloadavg()[0]

    width = max(len(k) for k in res)
    for k, v in res.items():
        print(f"{k:<{width}}  {v:.4g}" if isinstance(v, float) else f"{k:<{width}}  {v}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
