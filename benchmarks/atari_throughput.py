"""Atari throughput (issue 19): TRPO's single-path sampling, policy inference included, against
``AtariVectorEnv``'s random-action rate with the same game, copies and threads, interleaved in
one process; and the policy update's time against one plain gradient on the same batch.

    python benchmarks/atari_throughput.py [--game pong] [--envs 8] [--steps 4096] [--reps 3]

Prints a Markdown summary and writes benchmarks/out/atari/throughput.json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch


def random_rate(game: str, n: int, threads: int, steps: int) -> float:
    """Agent steps per second of ``AtariVectorEnv`` with uniformly random actions."""
    from ale_py.vector_env import AtariVectorEnv

    from optexp.envs.atari import rom_of

    env = AtariVectorEnv(
        rom_of(game), n, num_threads=threads, autoreset_mode="SameStep", full_action_space=True,
        noop_max=30, reward_clipping=False, use_fire_reset=False,
    )  # fmt: skip
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    T = steps // n
    acts = rng.integers(18, size=(T, n))
    t0 = time.perf_counter()
    for t in range(T):
        env.step(acts[t])
    dt = time.perf_counter() - t0
    env.close()
    return T * n / dt


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--game", default="ALE/Pong-v5")
    ap.add_argument("--envs", type=int, default=8)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=4096)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--out", default="benchmarks/out/atari/throughput.json")
    a = ap.parse_args()
    torch.set_num_threads(1)

    from optexp.config import make_config
    from optexp.envs.make import make_env
    from optexp.run.trainer import build
    from optexp.sampling.single_path import SinglePathSampler

    env = make_env(a.game, a.envs, seed=0, threads=a.threads)
    cfg = make_config({"env": a.game, "num_envs": a.envs, "steps_per_iter": a.steps})
    comp = build(cfg)
    policy = comp.algo.policy
    sampler = SinglePathSampler(env=env, seed=0)
    sampler.collect(policy, a.envs * 8)  # warm up
    ref, ours = [], []
    for _ in range(a.reps):  # interleaved: the machine's load drifts
        ref.append(random_rate(a.game, a.envs, a.threads, a.steps))
        t0 = time.perf_counter()
        sampler.collect(policy, a.steps)
        ours.append(a.steps / (time.perf_counter() - t0))
    env.close()

    # the update on one batch against one plain gradient of the surrogate on the same batch
    from optexp.algos.problem import PolicyGradientProblem

    algo = comp.algo
    sample = algo.source.collect(policy)
    t0 = time.perf_counter()
    prob = PolicyGradientProblem(policy=policy, batch=sample.batch, fvp_subsample=cfg.fvp_subsample)
    prob.gradient()
    t_grad = time.perf_counter() - t0
    t0 = time.perf_counter()
    prob = PolicyGradientProblem(
        policy=policy, batch=sample.batch, damping=cfg.cg_damping, fvp_subsample=cfg.fvp_subsample,
        generator=torch.Generator().manual_seed(0),
    )  # fmt: skip
    algo.rule.step(prob)
    t_step = time.perf_counter() - t0
    t0 = time.perf_counter()
    assert algo.fitter is not None and sample.value_obs is not None
    algo.fitter.fit(sample.value_obs, sample.value_targets)
    t_vf = time.perf_counter() - t0
    comp.env.close()

    res = {
        "game": a.game, "envs": a.envs, "threads": a.threads, "steps": a.steps,
        "random_rate": ref, "trpo_sampling_rate": ours,
        "ratio_median": statistics.median(ours) / statistics.median(ref),
        "update_seconds": t_step, "plain_gradient_seconds": t_grad, "value_fit_seconds": t_vf,
        "update_over_gradient": t_step / t_grad,
    }  # fmt: skip
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=2))
    print(f"| {a.game}, {a.envs} copies, {a.threads} threads, {a.steps} steps × {a.reps} | |")
    print("|---|---|")
    print(f"| AtariVectorEnv, random actions | {', '.join(f'{x:.0f}' for x in ref)} steps/s |")
    print(f"| TRPO sampling (CNN inference) | {', '.join(f'{x:.0f}' for x in ours)} steps/s |")
    print(f"| ratio of medians | {res['ratio_median']:.2f} |")
    print(
        f"| TRPO policy step / one plain gradient | {t_step:.1f} s / {t_grad:.1f} s = "
        f"{t_step / t_grad:.1f} |"
    )
    print(f"| value fit | {t_vf:.1f} s |")


if __name__ == "__main__":
    main()
