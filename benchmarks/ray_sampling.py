"""Ray sampling against the local sampler, in one process, for the same batches.

    python benchmarks/ray_sampling.py --env Hopper-v5 --steps 20000 --num-envs 8 --workers 2 \
        [--vec-env auto] [--batches 5] [--ray-address ADDR] [--json out.json]

Both samplers collect ``--batches`` batches of ``--steps`` steps of the same 64-64 tanh policy
from the same seed, interleaved (local, Ray, local, Ray, …) so that the machine's load falls on
both alike; a warm-up batch each comes first (the Ray one includes starting the actors). Reports
the median steps per second of each, their ratio, and whether the batches were bit for bit
equal (they are: the Ray backend's design), plus the load average before and after. On a
machine shared with other work the wall-clock ratio says little about idle cores, so the CPU
seconds are reported too: the local process's, the Ray driver's and the busiest actor's per
batch (their ratio is what the wall-clock ratio would be with a core for each actor).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import torch

from optexp.envs.make import make_env
from optexp.models.policies import make_policy
from optexp.sampling.ray_sampler import RaySampler
from optexp.sampling.single_path import SinglePathSampler


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--env", default="Hopper-v5")
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--num-envs", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--vec-env", default="auto")
    ap.add_argument("--batches", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ray-address", default="")
    ap.add_argument("--json", default="")
    a = ap.parse_args()
    torch.set_num_threads(1)
    load0 = os.getloadavg()[0]
    local_env = make_env(a.env, a.num_envs, seed=a.seed, backend=a.vec_env)
    torch.manual_seed(a.seed)
    policy = make_policy(local_env.single_observation_space, local_env.single_action_space)
    local = SinglePathSampler(env=local_env, seed=a.seed)
    t0 = time.perf_counter()
    ray_s = RaySampler(
        env=make_env(a.env, a.num_envs, seed=a.seed, backend=a.vec_env),
        env_id=a.env,
        vec_env=a.vec_env,
        workers=a.workers,
        seed=a.seed,
        address=a.ray_address,
    )
    times: dict[str, list[float]] = {"local": [], "ray": []}
    cpu: dict[str, list[float]] = {"local": [], "ray_driver": [], "ray_worker_max": []}
    actor_wall: list[float] = []
    equal = True
    for i in range(a.batches + 1):
        c1, t1 = time.process_time(), time.perf_counter()
        b_local = local.collect(policy, a.steps)
        c2, t2 = time.process_time(), time.perf_counter()
        b_ray = ray_s.collect(policy, a.steps)
        c3, t3 = time.process_time(), time.perf_counter()
        if i == 0:
            print(f"warm-up: Ray start + first batch {t3 - t0:.1f} s, local batch {t2 - t1:.2f} s")
            continue
        times["local"].append(t2 - t1)
        times["ray"].append(t3 - t2)
        cpu["local"].append(c2 - c1)
        cpu["ray_driver"].append(c3 - c2)
        cpu["ray_worker_max"].append(max(ray_s.worker_cpu))
        actor_wall.append(max(ray_s.worker_wall))
        equal &= all(
            torch.equal(getattr(b_local, k), getattr(b_ray, k))
            for k in ("obs", "actions", "log_probs", "rewards", "terminated", "truncated")
        )
    rate = {k: a.steps / statistics.median(v) for k, v in times.items()}
    out = {
        "env": a.env,
        "steps": a.steps,
        "num_envs": a.num_envs,
        "workers": a.workers,
        "vec_env": a.vec_env,
        "batches": a.batches,
        "local_steps_per_s": rate["local"],
        "ray_steps_per_s": rate["ray"],
        "ratio": rate["ray"] / rate["local"],
        "batches_equal": bool(equal),
        # CPU seconds per batch (medians): the local sampler's process; Ray's driver and its
        # busiest actor. local / (driver + busiest actor) is the rate ratio on idle cores.
        "cpu_s": {k: statistics.median(v) for k, v in cpu.items()},
        "ray_wall_s": statistics.median(times["ray"]),
        "slowest_actor_wall_s": statistics.median(actor_wall),
        "load_before": load0,
        "load_after": os.getloadavg()[0],
        "cpus": os.cpu_count(),
    }
    print(
        f"{a.env}, {a.steps}-step batches, {a.num_envs} envs: local {rate['local']:.0f} steps/s, "
        f"Ray {a.workers} workers {rate['ray']:.0f} steps/s, ratio {out['ratio']:.2f}; "
        f"batches equal: {equal}; load {load0:.1f} -> {out['load_after']:.1f} on "
        f"{out['cpus']} CPUs"
    )
    c = out["cpu_s"]
    print(
        f"CPU s per batch: local {c['local']:.2f}; Ray driver {c['ray_driver']:.2f}, busiest "
        f"actor {c['ray_worker_max']:.2f} (CPU-bound ratio "
        f"{c['local'] / (c['ray_driver'] + c['ray_worker_max']):.2f}); wall s per batch: Ray "
        f"{out['ray_wall_s']:.2f}, its slowest actor's collect {out['slowest_actor_wall_s']:.2f}"
    )
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=2)
    ray_s.close()


if __name__ == "__main__":
    main()
