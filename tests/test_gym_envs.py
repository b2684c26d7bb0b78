"""Gymnasium environments by id: discrete, continuous and MuJoCo, through the same trainer."""

import numpy as np
import pytest

import optexp
from optexp.envs import make_env

SMALL = {"iters": 2, "steps_per_iter": 512, "num_envs": 2, "progress": False}


@pytest.mark.parametrize("env", ["CartPole-v1", "Pendulum-v1"])
def test_classic_control_trains(tmp_path, env):
    res = optexp.train(env=env, out=str(tmp_path / env), **SMALL)
    assert len(res.rows) == 2


def test_pendulum_truncation_gives_final_obs():
    """At the time limit, ``final_obs`` is the state the 200th step reached (replayed here on a
    plain Gymnasium env with the same seed) and ``obs`` the next episode's reset."""
    import gymnasium as gym

    env = make_env("Pendulum-v1", 2, seed=0)
    for t in range(200):
        res = env.step(np.zeros((2, 1)))
        assert res.truncated.all() == (t == 199) and not res.terminated.any()
    ref = gym.make("Pendulum-v1")
    ref.reset(seed=1)  # copy i of the vector env is seeded with seed + i
    for _ in range(200):
        last, *_ = ref.step(np.zeros(1))
    np.testing.assert_array_equal(res.final_obs[1], last)
    assert not np.allclose(res.obs[1], last)  # already the reset observation
    assert abs(float(np.hypot(res.obs[1, 0], res.obs[1, 1])) - 1.0) < 1e-5  # (cos θ, sin θ)


def test_hopper_resume_bit_for_bit(tmp_path):
    pytest.importorskip("mujoco")
    kw = {"env": "Hopper-v5", "steps_per_iter": 256, "num_envs": 2, "progress": False}
    full = optexp.train(out=str(tmp_path / "full"), iters=3, **kw)
    optexp.train(out=str(tmp_path / "part"), iters=1, **kw)
    resumed = optexp.train(resume=tmp_path / "part", iters=3, progress=False)
    from optexp.run.logger import is_timing

    strip = lambda rows: [{k: v for k, v in r.items() if not is_timing(k)} for r in rows]
    assert strip(resumed.rows) == strip(full.rows)
