"""Atari throughput (issue 19): TRPO's single-path sampling, policy inference included, against
``AtariVectorEnv``'s random-action rate with the same game, copies and threads, interleaved in
one process; and the policy update's time against one plain gradient on the same batch.

    python benchmarks/atari_throughput.py [--game pong] [--envs 8] [--steps 4096] [--reps 3]
        [--no-update]

Rows: the reference (one ``AtariVectorEnv``, uniformly random actions, ``--threads`` threads);
TRPO's sampler as trained (one instance stepped whole, the default); the ``halves`` option's
two instances with inference for one half while the other emulates; and the halves stepped one
after the other. Per row: the CPU time a step of the emulators' threads (the process's CPU
less the Python thread's), of the CNN forward and of the rest of the Python thread (numpy
draws, frame storage, the wrapper's action log and resets, the batch arrays), and the wall
time's split: waiting for the emulators (``recv``), the CNN, the rest.
Prints a Markdown summary and writes benchmarks/out/atari/throughput.json.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import numpy as np
import torch


def random_rate(game: str, n: int, threads: int, steps: int) -> float:
    """Agent steps per second of ``AtariVectorEnv`` with uniformly random actions."""
    from ale_py.vector_env import AtariVectorEnv

    from optexp.envs.atari_ids import rom_of

    env = AtariVectorEnv(
        rom_of(game), n, num_threads=threads, autoreset_mode="SameStep", full_action_space=True,
        noop_max=30, reward_clipping=False, use_fire_reset=False,
    )  # fmt: skip
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    T = steps // n
    acts = rng.integers(18, size=(T, n))
    c0, t0 = time.process_time(), time.perf_counter()
    for t in range(T):
        env.step(acts[t])
    dt = time.perf_counter() - t0
    CPU_REF.append((time.process_time() - c0) / (T * n) * 1e3)
    env.close()
    return T * n / dt


CPU_REF: list[float] = []  # process CPU ms an agent step of the reference loops


class _Timed:
    """Wraps a callable and sums the wall time and the calling thread's CPU time in it."""

    def __init__(self, fn):
        self.fn, self.seconds, self.cpu = fn, 0.0, 0.0

    def __call__(self, *a, **k):
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            return self.fn(*a, **k)
        finally:
            self.seconds += time.perf_counter() - t0
            self.cpu += time.thread_time() - c0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--game", default="ALE/Pong-v5")
    ap.add_argument("--envs", type=int, default=8)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=4096)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--no-update", action="store_true", help="skip the update's timing")
    ap.add_argument("--out", default="benchmarks/out/atari/throughput.json")
    a = ap.parse_args()
    torch.set_num_threads(1)

    from optexp.config import make_config
    from optexp.envs.make import make_env
    from optexp.run.trainer import build
    from optexp.sampling.single_path import SinglePathSampler

    cfg = make_config({"env": a.game, "num_envs": a.envs, "steps_per_iter": a.steps})
    comp = build(cfg)
    policy = comp.algo.policy
    samplers = {
        "one instance (default)": SinglePathSampler(
            env=make_env(a.game, a.envs, seed=0, threads=a.threads), seed=0),
        "halves, overlapped": SinglePathSampler(
            env=make_env(a.game, a.envs, seed=0, threads=a.threads, halves=True), seed=0),
        "halves, no overlap": SinglePathSampler(
            env=make_env(a.game, a.envs, seed=0, threads=a.threads, halves=True), seed=0,
            overlap=False),
    }  # fmt: skip
    for s in samplers.values():
        s.collect(policy, a.envs * 8)  # warm up
    recv = {}
    for name, s in samplers.items():  # the wait for the emulators' step (send to recv)
        recv[name] = _Timed(s.env._raw_recv)
        s.env._raw_recv = recv[name]
    net = policy.logits_net  # the CNN (+ logits layer) the sampler's LogitsActor runs
    infer = _Timed(net.forward)
    net.forward = infer  # type: ignore[method-assign]
    ref: list[float] = []
    rates: dict[str, list[float]] = {k: [] for k in samplers}
    cpu: dict[str, list[float]] = {"reference": CPU_REF, **{k: [] for k in samplers}}
    main_cpu: dict[str, list[float]] = {k: [] for k in samplers}  # the Python thread's
    split = {k: {"wall": 0.0, "recv": 0.0, "cnn": 0.0, "cnn_cpu": 0.0} for k in samplers}
    load = [os.getloadavg()[0]]
    for _ in range(a.reps):  # interleaved: the machine's load drifts
        ref.append(random_rate(a.game, a.envs, a.threads, a.steps))
        for name, s in samplers.items():
            r0, i0, ic0 = recv[name].seconds, infer.seconds, infer.cpu
            c0, m0, t0 = time.process_time(), time.thread_time(), time.perf_counter()
            s.collect(policy, a.steps)
            dt = time.perf_counter() - t0
            cpu[name].append((time.process_time() - c0) / a.steps * 1e3)
            main_cpu[name].append((time.thread_time() - m0) / a.steps * 1e3)
            rates[name].append(a.steps / dt)
            sp = split[name]
            sp["wall"] += dt
            sp["recv"] += recv[name].seconds - r0
            sp["cnn"] += infer.seconds - i0
            sp["cnn_cpu"] += (infer.cpu - ic0) / a.steps * 1e3
        load.append(os.getloadavg()[0])
    del net.forward
    for s in samplers.values():
        s.env.close()
    default = "one instance (default)"
    ours = rates[default]
    frac, cpu_split = {}, {}
    for name, sp in split.items():
        f = {"emulators": sp["recv"] / sp["wall"], "cnn": sp["cnn"] / sp["wall"]}
        f["bookkeeping"] = 1.0 - f["emulators"] - f["cnn"]
        frac[name] = f
        # CPU a step: the emulators' threads (process − Python thread), the CNN, other Python
        c, m = statistics.median(cpu[name]), statistics.median(main_cpu[name])
        cnn = sp["cnn_cpu"] / a.reps
        cpu_split[name] = {"emulators_ms": c - m, "cnn_ms": cnn, "python_other_ms": m - cnn}

    res = {
        "game": a.game, "envs": a.envs, "threads": a.threads, "steps": a.steps,
        "random_rate": ref, "trpo_sampling_rate": ours, "rates": rates,
        "cpu_ms_per_step": cpu, "main_thread_cpu_ms_per_step": main_cpu, "load_average": load,
        "wall_split": frac, "cpu_split_ms_per_step": cpu_split,
        "ratio_median": statistics.median(ours) / statistics.median(ref),
    }  # fmt: skip
    med = {k: statistics.median(v) for k, v in rates.items()}
    print(f"| {a.game}, {a.envs} copies, {a.threads} threads, {a.steps} steps × {a.reps}, "
          f"load {min(load):.1f}-{max(load):.1f} | agent steps/s | ratio of medians | CPU ms a "
          "step: emulators + CNN + other Python | wall: emulators / CNN / rest |")  # fmt: skip
    print("|---|---|---|---|---|")
    print(f"| AtariVectorEnv, random actions | {', '.join(f'{x:.0f}' for x in ref)} | 1 | "
          f"{statistics.median(cpu['reference']):.3f} | |")  # fmt: skip
    for k, v in rates.items():
        c, f = cpu_split[k], frac[k]
        print(f"| TRPO sampling, {k} | {', '.join(f'{x:.0f}' for x in v)} | "
              f"{med[k] / statistics.median(ref):.2f} | {c['emulators_ms']:.3f} + "
              f"{c['cnn_ms']:.3f} + {c['python_other_ms']:.3f} | {f['emulators']:.0%} / "
              f"{f['cnn']:.0%} / {f['bookkeeping']:.0%} |")  # fmt: skip
    if a.no_update:
        comp.env.close()
        _write(a.out, res)
        return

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

    res.update({
        "update_seconds": t_step, "plain_gradient_seconds": t_grad, "value_fit_seconds": t_vf,
        "update_over_gradient": t_step / t_grad,
    })  # fmt: skip
    _write(a.out, res)
    print(
        f"| TRPO policy step / one plain gradient | {t_step:.1f} s / {t_grad:.1f} s = "
        f"{t_step / t_grad:.1f} |"
    )
    print(f"| value fit | {t_vf:.1f} s |")


def _write(out: str, res: dict) -> None:
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
