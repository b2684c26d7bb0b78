"""A real 100K-step Pong batch (Table 3's single-path size): its bytes and the process's RSS.

python benchmarks/atari_batch_memory.py      (about 3 minutes at 600 agent steps/s)
"""

from __future__ import annotations

import resource
import time

import torch

from optexp.data import FrameStacks
from optexp.envs.make import make_env
from optexp.models.policies import make_policy
from optexp.sampling.single_path import SinglePathSampler


def main() -> None:
    torch.set_num_threads(1)
    env = make_env("pong", 8, seed=0)
    pi = make_policy(env.single_observation_space, env.single_action_space, (20,), torso="cnn")
    sampler = SinglePathSampler(env=env, seed=0)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t0 = time.perf_counter()
    b = sampler.collect(pi, 100_000)
    dt = time.perf_counter() - t0
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    assert isinstance(b.obs, FrameStacks)
    print(
        f"steps {b.num_steps} in {dt:.0f} s ({b.num_steps / dt:.0f}/s); batch.nbytes "
        f"{b.nbytes / 1e9:.3f} GB ({b.obs.frames.shape[0]} frames); peak RSS {rss0:.0f} MB "
        f"before, {rss1:.0f} MB after"
    )
    env.close()


if __name__ == "__main__":
    main()
